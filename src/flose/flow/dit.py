"""Psi: the flow model, a point-cloud Diffusion Transformer (DiT) in the style of Rectified Point Flow.

The config, the block and the model; the attention, feed-forward and embedding layers are in
:mod:`flose.flow.layers`.

Architecture (paper "Conditional flow matching"; RPF's ``PointCloudDiT`` for the sizes)::

    C = [F | Xi(coords, normals, x_t, flag)]              (B, M, 64 + 210 = 274)
    h = Linear(274 -> D)(C) + E[flag]                     learned Q/T embedding, E in R^{2 x D}
    c = MLP(sinusoid(1000 t))                             (B, D), shared by all layers (DiT)
    per layer (x depth), pre-norm, adaLN-Zero on every sub-block:
        h += g1 * PartAttn (LN(h) * (1 + s1) + b1)        attention within Q and within T separately
        h += g2 * GlobalAttn(LN(h) * (1 + s2) + b2)       attention over all M = n_query + n_target points
        h += g3 * GEGLU-FF  (LN(h) * (1 + s3) + b3)       D -> 2*4D (value, gate) -> 4D -> D
        (b_i, s_i, g_i) = Linear(D -> 9D)(SiLU(c)), zero-initialised (so every block starts as identity)
    v_hat = MLP(LN(h) * (1 + s) + b)                      D -> D -> D/2 -> 3, SiLU, last layer zero-init, no bias

Attention uses ``torch.nn.functional.scaled_dot_product_attention`` (flash / memory-efficient kernels on
GPU), with QK-norm: RMSNorm over the head dimension of q and k (learned gain of ``head_dim``), computed
in float32. The part-wise attention folds the two parts into the batch, ``(B, 2N, .) -> (2B, N, .)``
(a free view because rows ``[:N]`` are Q and ``[N:]`` are T); unequal part sizes fall back to two calls.

Parameters. ``preset("paper")``: 47,132,160; ``preset("cpu")``: 2,054,144. RPF's PointCloudDiT at the
same sizes has ~43.08M: its two attention pre-norms per layer each own a time MLP (256 -> 512 -> 512)
and a (512 -> 2*512) shift/scale (~11.0M in all), and its feed-forward norm is a plain LayerNorm, no
gates. Here one time MLP is shared (DiT), and each layer has one adaLN-Zero (512 -> 9*512: shift, scale,
gate for all three sub-blocks, 14.2M in all), plus a final adaLN (0.5M): +4.05M net. The rest
(input projection 274 -> 512, Q/T embedding, qkv/out projections, GEGLU 512 -> 4096 -> 512, head) has
RPF's sizes.

Precision. The residual stream, all norms, the time path (sinusoid, MLP, adaLN modulations) and the
output head are float32 even under ``torch.autocast`` (the head runs with autocast disabled, as RPF's
does); the big matmuls (input projection, qkv, out-proj, feed-forward) and the attention follow
autocast (bf16/fp16). ``forward`` always returns float32.

API -- the two ways to call the model
-------------------------------------
1. Cached (use this in training and in the Euler loop)::

       cond = model.prepare(feats, coords, normals, n_query)   # once per batch / object
       v_hat = model(x_t, t, cond)                             # every step; x_t (B, M, 3), t (B,) or float

   ``prepare`` projects everything that does not depend on ``x_t`` or ``t`` -- the features F, the
   Fourier codes of coords / normals / flag, the projection bias and the Q/T embedding -- into a
   ``(B, M, D)`` float32 tensor ``FlowCondition.h0``. Because the input projection is linear,
   ``Linear(C) = h0 + W_x @ ff(x_t)`` exactly; each step only encodes ``x_t`` (63 values per point) and
   does one ``(63 -> D)`` matmul before the transformer. In training call ``prepare`` inside the
   autograd graph (no ``no_grad``) if the features are produced by a trainable module.

2. Literal (paper's formula, for checks): ``model(x_t, t, C, n_query)`` with
   ``C = build_condition(F, model.xi(coords, normals, x_t, flag))`` rebuilt with the current ``x_t``.
   ``x_t`` is then only checked against the raw ``x_t`` columns of ``C`` (``check_xt=True``), so a
   stale ``C`` raises instead of silently using old positions.

``model.velocity_fn(cond)`` returns ``f(x_t, t) -> v_hat``, the ``model_fn`` expected by
``flose.flow.cfm.cfm_loss`` and ``flose.flow.cfm.euler_sample``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import torch
import torch.nn.functional as Fn
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from flose.flow.encoding import PositionalEncoder, make_flag
from flose.flow.cfm import output_to_velocity
from flose.flow.layers import (GEGLU, Attention, GlobalAttention, PartwiseAttention, layer_norm32, modulate, no_autocast,
                               timestep_embedding)

__all__ = ["DiTConfig", "FlowCondition", "FlowDiT", "PartwiseAttention", "GlobalAttention",
           "Attention", "timestep_embedding"]


# --------------------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DiTConfig:
    """Sizes of :class:`FlowDiT`. Use :meth:`preset` for the named ones.

    ``head_hidden`` defaults to ``(width, width // 2)`` (paper preset: 512 -> 512 -> 256 -> 3).
    ``time_scale`` multiplies ``t in [0, 1]`` before the sinusoid (DiT's 0..1000 timestep range, so
    the 256 sinusoid channels with periods 2pi..2pi*1e4 resolve t; with raw t most of them are flat).
    """

    width: int = 128
    depth: int = 4
    heads: int = 4
    feat_dim: int = 64
    n_freqs: int = 10
    ff_mult: int = 4
    time_freq_dim: int = 256
    time_scale: float = 1000.0
    head_hidden: tuple[int, ...] | None = None
    qk_norm: str = "rms"  # "rms" | "layer" | "none"
    dropout: float = 0.0
    grad_checkpoint: bool = False
    # how the network output is read (``flose.flow.cfm.output_to_velocity``): ``"velocity"`` (RPF / the
    # paper: the output is v itself) or ``"edm"`` (the output is a unit-variance correction of the
    # optimal linear x0 estimate, Karras et al. 2022; trains much faster, see cfm.edm_coeffs)
    param: str = "velocity"
    sigma_data: float = 0.25  # per-axis RMS of T^r in the normalised frame (edm only)

    PRESETS = ("cpu", "paper", "tiny")

    @classmethod
    def preset(cls, name: str, **overrides) -> "DiTConfig":
        """``"paper"``: RPF sizes (width 512, 6 layers, 8 heads, head 512-512-256-3), ~47.1M params.
        ``"cpu"``: width 128, 4 layers, 4 heads (~2.0M params), trains on 2 CPU cores.
        ``"tiny"``: width 32, 1 layer, 2 heads, for unit tests."""
        table = {
            "paper": dict(width=512, depth=6, heads=8),
            # edm output: converges much faster than velocity (docs/training.md#output-parametrisation-velocity-vs-edm)
            "cpu": dict(width=128, depth=4, heads=4, param="edm"),
            "tiny": dict(width=32, depth=1, heads=2, time_freq_dim=32),
        }
        if name not in table:
            raise ValueError(f"unknown DiT preset {name!r}; known: {sorted(table)}")
        return replace(cls(**table[name]), **overrides)

    def __post_init__(self):
        if self.width % self.heads:
            raise ValueError(f"width {self.width} not divisible by heads {self.heads}")
        if self.qk_norm not in ("rms", "layer", "none"):
            raise ValueError(f"qk_norm must be rms|layer|none, got {self.qk_norm!r}")
        if self.param not in ("velocity", "edm"):
            raise ValueError(f"param must be velocity|edm, got {self.param!r}")

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(self.head_hidden) if self.head_hidden is not None else (self.width, self.width // 2)


class DiTBlock(nn.Module):
    """Part-wise attention, global attention, GEGLU FF; each pre-LN with adaLN-Zero (shift, scale, gate)."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        D = cfg.width
        self.part_attn = Attention(D, cfg.heads, "part", cfg.qk_norm, cfg.dropout)
        self.global_attn = Attention(D, cfg.heads, "global", cfg.qk_norm, cfg.dropout)
        self.ff = GEGLU(D, cfg.ff_mult, cfg.dropout)
        self.ada = nn.Linear(D, 9 * D)  # evaluated in float32 by FlowDiT, outside autocast

    def forward(self, h: Tensor, mod: Tensor, n_query: int, target_only: bool = False) -> Tensor:
        """``h (B, M, D)`` float32, ``mod (B, 9D)`` float32 = ``ada(SiLU(c))``. ``target_only``: return the T rows
        ``[n_query:]`` only (the Q rows still serve as keys and values of the global attention), for a last block
        whose Q rows nobody reads."""
        s1, c1, g1, s2, c2, g2, s3, c3, g3 = mod.chunk(9, dim=-1)
        h = h + g1.unsqueeze(1) * self.part_attn(modulate(layer_norm32(h), s1, c1), n_query).float()
        q0 = n_query if target_only else 0
        h = h[:, q0:] + g2.unsqueeze(1) * self.global_attn(modulate(layer_norm32(h), s2, c2), queries_from=q0).float()
        h = h + g3.unsqueeze(1) * self.ff(modulate(layer_norm32(h), s3, c3)).float()
        return h


# --------------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------------


@dataclass
class FlowCondition:
    """Step-independent part of the model input, from :meth:`FlowDiT.prepare`.

    ``h0 (B, M, D)`` float32 = ``W_static @ [F, ff(coords), ff(normals), ff(flag)] + bias + E[flag]``.
    Reuse it for every Euler step / every ``t`` of the same batch; it holds the autograd graph of the
    features if they require grad.
    """

    h0: Tensor
    n_query: int

    @property
    def batch(self) -> int:
        return self.h0.shape[0]

    @property
    def n_points(self) -> int:
        return self.h0.shape[1]

    def repeat(self, k: int) -> "FlowCondition":
        """Each sample ``k`` times (``repeat_interleave`` on the batch), e.g. for several generations."""
        return FlowCondition(self.h0.repeat_interleave(k, dim=0), self.n_query)

    def detach(self) -> "FlowCondition":
        return FlowCondition(self.h0.detach(), self.n_query)


class FlowDiT(nn.Module):
    """The flow network ``Psi(t, x_t | C) -> v_hat``; see the module docstring for the API."""

    def __init__(self, config: DiTConfig | None = None):
        super().__init__()
        cfg = config if config is not None else DiTConfig.preset("cpu")
        self.config = cfg
        D = cfg.width
        self.xi = PositionalEncoder(cfg.n_freqs)
        self.feat_dim = cfg.feat_dim
        self.cond_dim = cfg.feat_dim + self.xi.out_dim  # 64 + 210 = 274
        s = self.xi.slices["noisy"]
        self._noisy_cols = slice(cfg.feat_dim + s.start, cfg.feat_dim + s.stop)

        self.in_proj = nn.Linear(self.cond_dim, D)
        self.part_embed = nn.Embedding(2, D)  # 0: query / anchor, 1: target
        self.t_mlp = nn.Sequential(nn.Linear(cfg.time_freq_dim, D), nn.SiLU(), nn.Linear(D, D))
        self.blocks = nn.ModuleList(DiTBlock(cfg) for _ in range(cfg.depth))
        self.final_ada = nn.Linear(D, 2 * D)
        dims = (D, *cfg.hidden)
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.SiLU()]
        layers.append(nn.Linear(dims[-1], 3, bias=False))
        self.head = nn.Sequential(*layers)
        self.reset_parameters()

    # -- init ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def reset_parameters(self) -> None:
        """DiT init: xavier-uniform linears, zero biases; N(0, 0.02) time MLP and Q/T embedding;
        adaLN modulations and the last head layer zero (the model starts as v_hat = 0)."""
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.part_embed.weight, std=0.02)
        for m in self.t_mlp:
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.02)
        for blk in self.blocks:
            nn.init.zeros_(blk.ada.weight)
            nn.init.zeros_(blk.ada.bias)
        nn.init.zeros_(self.final_ada.weight)
        nn.init.zeros_(self.final_ada.bias)
        nn.init.zeros_(self.head[-1].weight)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # -- inputs -------------------------------------------------------------------------------------
    def _part_ids(self, B: int, M: int, n_query: int, device) -> Tensor:
        ids = torch.ones(M, dtype=torch.long, device=device)
        ids[:n_query] = 0
        return ids.expand(B, M)

    def prepare(
        self,
        feats: Tensor,
        coords: Tensor,
        normals: Tensor,
        n_query: int,
        flag: Tensor | None = None,
    ) -> FlowCondition:
        """Project the step-independent inputs once.

        Args:
            feats: fused features F ``(B, M, feat_dim)`` (``fuse_features``); zeros for "no features".
            coords: input positions ``(B, M, 3)`` -- Q (model frame) then T (observed frame), normalised.
            normals: ``(B, M, 3)``.
            n_query: number of Q rows (the first ``n_query`` of ``M``).
            flag: ``(B, M, 1)``; default 0 on Q rows, 1 on T rows (``make_flag``).
        """
        B, M, _ = coords.shape
        if feats.shape[:2] != (B, M) or feats.shape[-1] != self.feat_dim:
            raise ValueError(f"feats must be (B, M, {self.feat_dim}) = ({B}, {M}, {self.feat_dim}), got {tuple(feats.shape)}")
        if normals.shape != coords.shape:
            raise ValueError(f"normals {tuple(normals.shape)} != coords {tuple(coords.shape)}")
        if flag is None:
            flag = make_flag(B, n_query, M - n_query, device=coords.device)
        ec, en, ef = self.xi.static(coords, normals, flag)
        zeros = ec.new_zeros(B, M, self._noisy_cols.stop - self._noisy_cols.start)
        c_static = torch.cat((feats.to(ec.dtype), ec, en, zeros, ef), dim=-1)  # x_t columns left at 0
        h0 = self.in_proj(c_static).float() + self.part_embed(self._part_ids(B, M, n_query, coords.device)).float()
        return FlowCondition(h0, n_query)

    def _time(self, t: Tensor | float, B: int, device) -> Tensor:
        t = torch.as_tensor(t, dtype=torch.float32, device=device)
        if t.dim() == 0:
            t = t.expand(B)
        t = t.reshape(-1)
        if t.shape[0] != B:
            raise ValueError(f"t must be a scalar or (B,) = ({B},), got {tuple(t.shape)}")
        return t

    # -- forward ------------------------------------------------------------------------------------
    def forward(
        self,
        x_t: Tensor,
        t: Tensor | float,
        cond: FlowCondition | Tensor,
        n_query: int | None = None,
        check_xt: bool = True,
        target_only: bool = False,
    ) -> Tensor:
        """Velocity ``v_hat (B, M, 3)`` float32 at positions ``x_t (B, M, 3)`` and time ``t`` (``(B,)`` or scalar).

        ``cond`` is a :class:`FlowCondition` (cached path; ``n_query`` is taken from it) or the full
        condition tensor ``C (B, M, 274)`` built with this ``x_t`` (``n_query`` then required).
        ``target_only``: only the T rows, ``(B, M - n_query, 3)``, the same values as those rows of the full output
        (the last block skips the Q rows' global-attention queries, feed-forward and head, which nothing else reads).
        """
        B, M, _ = x_t.shape
        if isinstance(cond, FlowCondition):
            if cond.h0.shape[:2] != (B, M):
                raise ValueError(f"FlowCondition is for (B, M) = {tuple(cond.h0.shape[:2])}, x_t is {(B, M)}")
            if n_query is not None and n_query != cond.n_query:
                raise ValueError(f"n_query {n_query} != FlowCondition.n_query {cond.n_query}")
            n_query = cond.n_query
            w_x = self.in_proj.weight[:, self._noisy_cols]
            h = cond.h0 + Fn.linear(self.xi.dynamic(x_t), w_x).float()
        else:
            C = cond
            if n_query is None:
                raise ValueError("n_query is required when cond is a condition tensor C")
            if C.shape[:2] != (B, M) or C.shape[-1] != self.cond_dim:
                raise ValueError(f"C must be ({B}, {M}, {self.cond_dim}), got {tuple(C.shape)}")
            if check_xt:
                raw = C[..., self._noisy_cols.start: self._noisy_cols.start + 3].float()
                tol = 1e-4 if C.dtype in (torch.float32, torch.float64) else 1e-2
                if not torch.allclose(raw, x_t.float(), atol=tol, rtol=tol):
                    raise ValueError("C was not built with this x_t (its noisy-coordinate columns differ)")
            h = self.in_proj(C).float() + self.part_embed(self._part_ids(B, M, n_query, C.device)).float()

        dev = x_t.device.type
        with no_autocast(dev):
            tt = self._time(t, B, x_t.device)
            c = Fn.silu(self.t_mlp(timestep_embedding(tt * self.config.time_scale, self.config.time_freq_dim)))
            mods = [blk.ada(c) for blk in self.blocks]
            shift, scale = self.final_ada(c).chunk(2, dim=-1)

        last = len(self.blocks) - 1
        for i, (blk, mod) in enumerate(zip(self.blocks, mods)):
            if self.config.grad_checkpoint and self.training and torch.is_grad_enabled():
                h = checkpoint(blk, h, mod, n_query, target_only and i == last, use_reentrant=False)
            else:
                h = blk(h, mod, n_query, target_only and i == last)

        with no_autocast(dev):
            return self.head(modulate(layer_norm32(h), shift, scale))

    def velocity_fn(self, cond: FlowCondition, target_only: bool = False) -> Callable[[Tensor, Tensor], Tensor]:
        """``model_fn(x_t, t) -> v_hat`` bound to a prepared condition (for ``cfm_loss`` / ``euler_sample``).
        ``target_only``: the Q rows of ``v_hat`` are 0 and only the T rows are computed (for the Euler sampler,
        which resets the Q rows after every step)."""

        def fn(x_t: Tensor, t: Tensor) -> Tensor:
            if not target_only:
                return output_to_velocity(self(x_t, t, cond), x_t, t, self.config.param, self.config.sigma_data)
            nq = cond.n_query
            x_T = x_t[:, nq:]
            v = output_to_velocity(self(x_t, t, cond, target_only=True), x_T, t, self.config.param,
                                   self.config.sigma_data)
            return torch.cat((v.new_zeros(x_t.shape[0], nq, v.shape[-1]), v), dim=1)

        return fn

    def forward_parts(
        self,
        x_t: Tensor,
        t: Tensor | float,
        feats: Tensor,
        coords: Tensor,
        normals: Tensor,
        n_query: int,
        flag: Tensor | None = None,
    ) -> Tensor:
        """One-shot convenience: ``prepare`` + ``forward`` (nothing cached)."""
        return self(x_t, t, self.prepare(feats, coords, normals, n_query, flag))
