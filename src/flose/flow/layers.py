"""The flow model's building blocks: the time embedding, multi-head attention (part-wise and global) with
per-head query/key norms, the GEGLU feed-forward, and the float32 layer norm and adaLN modulation they use."""

from __future__ import annotations

import math
from contextlib import nullcontext

import torch
import torch.nn.functional as Fn
from torch import Tensor, nn



def timestep_embedding(t: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding ``(B,) -> (B, dim)`` as ``[cos(t w_i) | sin(t w_i)]``, float32."""
    half = dim // 2
    w = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[:, None] * w[None]
    emb = torch.cat((torch.cos(ang), torch.sin(ang)), dim=-1)
    if dim % 2:
        emb = Fn.pad(emb, (0, 1))
    return emb


def no_autocast(device_type: str):
    # devices without autocast (e.g. ``meta``, used by the device tests) have nothing to switch off
    if not torch.amp.is_autocast_available(device_type):
        return nullcontext()
    return torch.autocast(device_type=device_type, enabled=False)


def layer_norm32(x: Tensor, eps: float = 1e-6) -> Tensor:
    """Affine-free LayerNorm in float32 whatever autocast says."""
    with no_autocast(x.device.type):
        x = x.float()
        return Fn.layer_norm(x, (x.shape[-1],), eps=eps)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class HeadNorm(nn.Module):
    """QK-norm over the last (head) axis, float32 internally, output in the dtype of the input.

    ``kind="rms"``: ``x / rms(x) * g`` (g of size head_dim, shared by the heads); ``"layer"``: LayerNorm.
    """

    def __init__(self, head_dim: int, kind: str = "rms", eps: float = 1e-6):
        super().__init__()
        self.kind, self.eps = kind, eps
        self.weight = nn.Parameter(torch.ones(head_dim)) if kind != "none" else None

    def forward(self, x: Tensor) -> Tensor:
        if self.kind == "none":
            return x
        xf = x.float()
        if self.kind == "rms":
            y = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        else:
            y = Fn.layer_norm(xf, (xf.shape[-1],), eps=self.eps)
        return (y * self.weight.float()).to(x.dtype)


class Attention(nn.Module):
    """Multi-head self-attention with QK-norm over ``(B, M, D)``.

    ``mode="global"``: every point attends to all ``M`` points of its sample.
    ``mode="part"``: rows ``[:n_query]`` attend only among themselves, rows ``[n_query:]`` likewise.
    """

    def __init__(self, dim: int, heads: int, mode: str, qk_norm: str = "rms", dropout: float = 0.0):
        super().__init__()
        if mode not in ("part", "global"):
            raise ValueError(mode)
        self.mode, self.heads, self.head_dim, self.dropout = mode, heads, dim // heads, dropout
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        self.q_norm = HeadNorm(self.head_dim, qk_norm)
        self.k_norm = HeadNorm(self.head_dim, qk_norm)
        self.out = nn.Linear(dim, dim)

    def _attend(self, qkv: Tensor, queries_from: int = 0) -> Tensor:
        """``qkv (b, L, 3, H, hd) -> (b, L - queries_from, H*hd)``."""
        b, L = qkv.shape[:2]
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (b, H, L, hd) each
        q = q[:, :, queries_from:]
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        o = Fn.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return o.transpose(1, 2).reshape(b, L - queries_from, -1)

    def forward(self, x: Tensor, n_query: int | None = None, queries_from: int = 0) -> Tensor:
        """``queries_from`` (global mode): only rows ``[queries_from:]`` ask (every row is still a key/value); the
        output then has ``M - queries_from`` rows, each equal to the row of the full output."""
        B, M, D = x.shape
        qkv = self.qkv(x).view(B, M, 3, self.heads, self.head_dim)
        if self.mode == "global" and queries_from:
            return self.out(self._attend(qkv, queries_from))
        if self.mode == "global":
            o = self._attend(qkv)
        else:
            if n_query is None or not 0 < n_query < M:
                raise ValueError(f"part attention needs 0 < n_query < M, got n_query={n_query}, M={M}")
            if 2 * n_query == M:  # (B, 2N, .) -> (2B, N, .): sample b, part p is row 2b + p
                o = self._attend(qkv.reshape(2 * B, n_query, 3, self.heads, self.head_dim))
                o = o.reshape(B, M, -1)
            else:
                o = torch.cat((self._attend(qkv[:, :n_query]), self._attend(qkv[:, n_query:])), dim=1)
        return self.out(o)


def PartwiseAttention(dim: int, heads: int, qk_norm: str = "rms", dropout: float = 0.0) -> Attention:
    """Attention within Q and within T separately (see :class:`Attention`)."""
    return Attention(dim, heads, "part", qk_norm, dropout)


def GlobalAttention(dim: int, heads: int, qk_norm: str = "rms", dropout: float = 0.0) -> Attention:
    """Attention over all points of a sample (see :class:`Attention`)."""
    return Attention(dim, heads, "global", qk_norm, dropout)


class GEGLU(nn.Module):
    """Feed-forward ``D -> 2*hidden -> (a * gelu(g)) -> D`` (diffusers' ``FeedForward(geglu)`` shape)."""

    def __init__(self, dim: int, mult: int = 4, dropout: float = 0.0):
        super().__init__()
        hidden = dim * mult
        self.proj = nn.Linear(dim, 2 * hidden)
        self.drop = nn.Dropout(dropout)
        self.out = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        a, g = self.proj(x).chunk(2, dim=-1)
        return self.out(self.drop(a * Fn.gelu(g)))


