"""The layers of Phi, PTv3's building blocks in pure PyTorch over the index structures of a :class:`Level`.

* **Patch attention** (:func:`serialized_patch_attention`, :class:`SerializedAttention`): points are
  sorted by one serialisation order, each cloud's sequence is cut into patches of ``patch_size`` (the
  last one padded; pads are masked out of the keys, so their content cannot leak), and multi-head
  attention runs inside patches with ``scaled_dot_product_attention``.
* **Conditional positional encoding (xCPE).** PTv3 uses a 3x3x3 submanifold sparse conv (spconv) ->
  Linear -> LayerNorm, added to the residual. :class:`VoxelConv` is a submanifold voxel conv in pure
  torch: the 27 neighbours of every voxel come from the level's sorted voxel keys, and the conv is
  spconv's gather -> one GEMM per kernel offset (occupied pairs only) -> ``index_add_``. Where several
  level-0 points share a voxel, the conv reads voxel means and its output is broadcast back to the points
  (the residual keeps points distinct). The stem is the same conv with a 5x5x5 kernel (PTv3's embedding)
  plus a per-point linear term, so co-voxel points stay distinguishable.
* **Grid pooling / unpooling** (:class:`GridPooling`, :class:`GridUnpooling`): ``coords // stride`` ->
  ``torch.unique`` -> ``scatter_reduce`` (max) of projected features (Linear -> reduce -> norm -> GELU),
  as PTv3's ``SerializedPooling`` (whose ``code >> 3`` is the same parent voxel). Unpooling maps coarse
  features back through the inverse indices and adds the projected skip connection (PTv3's
  ``SerializedUnpooling``).
* **Cross-cloud exchange** (:class:`CrossCloudBlock`, a design choice beyond PTv3; see its docstring).

Randomness (drop path) only in training mode, from the global torch RNG.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from flose.features.overlap.config import OverlapEncoderConfig
from flose.features.overlap.levels import Level, PatchIndex

__all__ = [
    "serialized_patch_attention",
    "VoxelConv",
    "DropPath",
    "MLP",
    "SerializedAttention",
    "Block",
    "CrossCloudBlock",
    "GridPooling",
    "GridUnpooling",
]


def _low_precision(x: torch.Tensor) -> torch.Tensor:
    """Cast to the autocast dtype when autocast is on (halves the memory of large gathers)."""
    dev = x.device.type
    if torch.is_autocast_enabled(dev):
        return x.to(torch.get_autocast_dtype(dev))
    return x


def serialized_patch_attention(
    qkv: torch.Tensor, index: PatchIndex, num_heads: int, pad_fill: torch.Tensor | float | None = None
) -> torch.Tensor:
    """Multi-head attention within groups: ``qkv`` (M, 3C) -> (M, C).

    Points are gathered into the padded (P, K) layout of ``index``; padded slots are filled with
    ``pad_fill`` (0 by default; any value gives the same result) and masked out of the keys. Full
    groups and partial groups go through two ``scaled_dot_product_attention`` calls (no mask needed for
    the former).
    """
    c3 = qkv.shape[1]
    c = c3 // 3
    if pad_fill is None:
        pad = qkv.new_zeros(1, c3)
    else:
        pad = torch.as_tensor(pad_fill, dtype=qkv.dtype, device=qkv.device).expand(1, c3)
    x = torch.cat([qkv, pad], 0).index_select(0, index.gather)
    x = x.view(index.num_groups, index.group_size, 3, num_heads, c // num_heads).permute(2, 0, 3, 1, 4)
    q, k, v = x.unbind(0)
    nf = index.num_full
    outs = []
    if nf > 0:
        outs.append(F.scaled_dot_product_attention(q[:nf], k[:nf], v[:nf]))
    if nf < index.num_groups:
        mask = index.valid[:, None, None, :]
        outs.append(F.scaled_dot_product_attention(q[nf:], k[nf:], v[nf:], attn_mask=mask))
    out = outs[0] if len(outs) == 1 else torch.cat(outs, 0)
    out = out.transpose(1, 2).reshape(index.num_groups * index.group_size, c)
    return out.index_select(0, index.slot)


class VoxelConv(nn.Module):
    """Submanifold voxel convolution in pure torch (stand-in for spconv's ``SubMConv3d``).

    ``out[v] = b + sum_o W_o x[v + o]`` over the ``kernel**3`` offsets o, evaluated only at occupied
    voxels and only for occupied neighbours (gather -> one GEMM per offset -> ``index_add_``, as spconv's
    gather-GEMM-scatter). On levels where several points share a voxel, ``x[v]`` is the mean of its points
    and the output is broadcast back to them; ``self_term`` adds a per-point linear term on top.
    """

    def __init__(self, cin: int, cout: int, kernel: int = 3, bias: bool = True, self_term: bool = False):
        super().__init__()
        self.cin, self.cout, self.kernel = cin, cout, kernel
        taps = kernel**3
        self.weight = nn.Parameter(torch.empty(taps, cin, cout))
        self.bias = nn.Parameter(torch.zeros(cout)) if bias else None
        bound = 1.0 / math.sqrt(taps * cin)
        nn.init.uniform_(self.weight, -bound, bound)
        self.self_lin = nn.Linear(cin, cout, bias=False) if self_term else None

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        in_idx, out_idx, taps = level.conv_pairs(self.kernel)
        xv = _low_precision(x)
        if level.vox_inv is not None:
            sums = xv.new_zeros(level.num_voxels, self.cin).index_add_(0, level.vox_inv, xv)
            xv = sums / level.vox_counts[:, None].to(xv.dtype)
        # split / unbind (not slicing): their backward is one cat / stack, not one zero-filled
        # full-size gradient per kernel offset.
        w = self.weight.to(xv.dtype).unbind(0)
        xg = xv.index_select(0, in_idx).split([b - a for _, a, b in taps], 0)
        y = torch.cat([xs @ w[t] for xs, (t, _, _) in zip(xg, taps)], 0)
        out = y.new_zeros(level.num_voxels, self.cout).index_add_(0, out_idx, y)
        if self.bias is not None:
            out = out + self.bias.to(out.dtype)
        if level.vox_inv is not None:
            out = out.index_select(0, level.vox_inv)
        if self.self_lin is not None:
            out = out + self.self_lin(x)
        return out

    def extra_repr(self) -> str:
        return f"{self.cin}, {self.cout}, kernel={self.kernel}, self_term={self.self_lin is not None}"


def _norm(kind: str, c: int, momentum: float) -> nn.Module:
    return nn.BatchNorm1d(c, eps=1e-3, momentum=momentum) if kind == "bn" else nn.LayerNorm(c)


class DropPath(nn.Module):
    """Stochastic depth per point (as PTv3, whose "batch" dimension is the point list)."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.p == 0.0 or not self.training:
            return x
        keep = x.new_empty(x.shape[0], 1).bernoulli_(1.0 - self.p)
        return x * keep / (1.0 - self.p)


class MLP(nn.Sequential):
    def __init__(self, c: int, ratio: float):
        h = int(c * ratio)
        super().__init__(nn.Linear(c, h), nn.GELU(), nn.Linear(h, c))


class SerializedAttention(nn.Module):
    def __init__(self, channels: int, num_heads: int, patch_size: int, qkv_bias: bool = True):
        super().__init__()
        self.num_heads, self.patch_size = num_heads, patch_size
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, level: Level, order_slot: int) -> torch.Tensor:
        index = level.patch_index(order_slot, self.patch_size)
        return self.proj(serialized_patch_attention(self.qkv(x), index, self.num_heads))


class Block(nn.Module):
    """PTv3 block: x += CPE(x); x += Attn(LN(x)) in serialised patches; x += MLP(LN(x)).

    One deviation from PTv3: with ``cfg.cpe_zero_init`` the gain of the CPE's LayerNorm starts at zero, so
    the CPE branch starts silent instead of adding a unit-variance random vector to the residual stream.
    ``order_slot`` picks the serialisation order; the encoder numbers its blocks with one counter over the
    whole network, so consecutive blocks use different orders, also across stages.
    """

    def __init__(self, channels, num_heads, patch_size, order_slot, cfg: OverlapEncoderConfig, drop_path=0.0):
        super().__init__()
        self.order_slot = order_slot
        self.cpe = VoxelConv(channels, channels, cfg.cpe_kernel)
        self.cpe_lin = nn.Linear(channels, channels)
        self.cpe_norm = nn.LayerNorm(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(channels, num_heads, patch_size, cfg.qkv_bias)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, cfg.mlp_ratio)
        self.drop_path = DropPath(drop_path)
        if cfg.cpe_zero_init:
            nn.init.zeros_(self.cpe_norm.weight)

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        x = x + self.cpe_norm(self.cpe_lin(self.cpe(x, level)))
        x = x + self.drop_path(self.attn(self.norm1(x), level, self.order_slot))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class CrossCloudBlock(nn.Module):
    """Cross-cloud exchange: global attention over all Q and T tokens of each sample, + MLP.

    The PTv3 blocks (attention *and* CPE) work within each cloud, but Q's overlap label depends on which
    part of the object T shows, so Q must see T. This pre-norm transformer block (attention + MLP) attends
    globally over all tokens of the sample at its level, Q and T together. ``cfg.cross_mode="cross"``
    masks it to *cross-attention*: Q tokens attend to all T tokens and T tokens to all Q tokens (within-cloud
    context is already provided by the PTv3 blocks); ``"joint"`` is plain self-attention over the
    concatenation. A learned Q/T embedding (init std ``cfg.side_embed_std``) is added to the attention input
    so that the two clouds are told apart from the first step. The encoder places these blocks at coarse
    levels, where a cloud has tens to a few hundred tokens, so global attention is cheap; the decoder
    carries the exchanged context to every point. (RPF instead serialises the union of all parts of an
    object, which makes sense when parts share a frame; Q and T do not, so proximity across clouds would be
    meaningless here.)
    """

    def __init__(self, channels: int, num_heads: int, cfg: OverlapEncoderConfig, drop_path: float = 0.0):
        super().__init__()
        self.num_heads = num_heads
        self.mode = cfg.cross_mode
        self.side_embed = nn.Parameter(torch.zeros(2, channels))
        nn.init.trunc_normal_(self.side_embed, std=cfg.side_embed_std, a=-2 * cfg.side_embed_std, b=2 * cfg.side_embed_std)
        self.norm1 = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels, bias=cfg.qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, cfg.mlp_ratio)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor, level: Level) -> torch.Tensor:
        h = self.norm1(x) + self.side_embed.index_select(0, level.side).to(x.dtype)
        qkv = self.qkv(h)
        idx = level.joint_index()
        mask = level.joint_mask(self.mode)
        b, l, c = idx.num_groups, idx.group_size, x.shape[1]
        t = torch.cat([qkv, qkv.new_zeros(1, 3 * c)], 0).index_select(0, idx.gather)
        q, k, v = t.view(b, l, 3, self.num_heads, c // self.num_heads).permute(2, 0, 3, 1, 4).unbind(0)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        a = a.transpose(1, 2).reshape(b * l, c).index_select(0, idx.slot)
        x = x + self.drop_path(self.proj(a))
        return x + self.drop_path(self.mlp(self.norm2(x)))


class GridPooling(nn.Module):
    """Voxel downsampling by a stride: Linear -> scatter-reduce into parent voxels -> norm -> GELU."""

    def __init__(self, cin: int, cout: int, cfg: OverlapEncoderConfig):
        super().__init__()
        self.proj = nn.Linear(cin, cout)
        self.norm = _norm(cfg.norm, cout, cfg.bn_momentum)
        self.act = nn.GELU()
        self.reduce = {"max": "amax", "mean": "mean"}[cfg.pool_reduce]

    def forward(self, x: torch.Tensor, fine: Level, coarse: Level) -> torch.Tensor:
        h = self.proj(x)
        idx = fine.pool_inv[:, None].expand_as(h)
        out = h.new_zeros(coarse.num_points, h.shape[1]).scatter_reduce_(0, idx, h, self.reduce, include_self=False)
        return self.act(self.norm(out))


class GridUnpooling(nn.Module):
    """Back to the finer level: proj(coarse)[inverse] + proj_skip(skip), each Linear -> norm -> GELU."""

    def __init__(self, cin: int, cskip: int, cout: int, cfg: OverlapEncoderConfig):
        super().__init__()
        self.proj = nn.Sequential(nn.Linear(cin, cout), _norm(cfg.norm, cout, cfg.bn_momentum), nn.GELU())
        self.proj_skip = nn.Sequential(nn.Linear(cskip, cout), _norm(cfg.norm, cout, cfg.bn_momentum), nn.GELU())

    def forward(self, x: torch.Tensor, skip: torch.Tensor, fine: Level) -> torch.Tensor:
        return self.proj_skip(skip) + self.proj(x).index_select(0, fine.pool_inv)
