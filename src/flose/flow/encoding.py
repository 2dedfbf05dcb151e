"""Conditioning of the flow model: positional encoder Xi, feature fusion, condition C.

The paper, Sec. 3 ("Feature encoding" and "Conditional flow matching"):

* ``F = norm(norm(O) + norm(S))`` -- per-point L2 normalisation of the overlap-aware features ``O``
  and the appearance features ``S`` (both ``F = 64`` wide), summed, normalised again;
* ``P = Xi(coords, normals, x_t, flag)`` -- NeRF-style Fourier features of each attribute separately;
* ``C = [F | P]`` -- concatenation along the last axis, then (inside the flow model) a linear projection.

Tensor layout (shared with ``flose.flow.dit`` / ``flose.flow.cfm``): a batch is ``(B, M, .)`` with
``M = n_query + n_target``; rows ``[:n_query]`` are the query ``Q`` (model surface, flag 0, the
anchor), rows ``[n_query:]`` the target ``T`` (observed points, flag 1). All coordinates are in the
normalised frame (centred, divided by the object diameter, see ``flose.conventions``).

Fourier features follow Rectified Point Flow (RPF): raw value, then ``sin(2^k x), cos(2^k x)`` for
``k = 0..n_freqs-1``, with **no factor pi** (RPF/nerf-pytorch ``log_sampling`` with ``max_freq_log2 =
n_freqs - 1``). With coordinates of a unit-diameter object in about ``[-0.5, 0.5]`` the lowest band
(``2^0``) is then monotonic over the whole object and the highest (``2^9 = 512`` rad per unit) resolves
about 1/500 of the diameter. Layout of the output per attribute of width ``d``::

    [x (d) | sin(2^0 x) (d) | cos(2^0 x) (d) | sin(2^1 x) (d) | cos(2^1 x) (d) | ...]

so a 3-vector gives ``3 + 2*3*10 = 63`` values, a scalar ``1 + 2*10 = 21``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
import torch.nn.functional as Fn

__all__ = [
    "fourier_embed",
    "fourier_dim",
    "PositionalEncoder",
    "l2_normalize",
    "fuse_features",
    "build_condition",
    "make_flag",
    "stack_parts",
    "XI_DIM",
    "FEAT_DIM",
    "COND_DIM",
]

#: Default number of frequency bands (RPF ``multires = 10``).
N_FREQS = 10
#: Width of the fused per-point features F (paper: F = 64).
FEAT_DIM = 64


def fourier_dim(d: int, n_freqs: int = N_FREQS, include_input: bool = True) -> int:
    """Output width of :func:`fourier_embed` for an input of width ``d``."""
    return (d if include_input else 0) + 2 * d * n_freqs


#: Width H of P = Xi(...): coords 63 + normals 63 + noisy coords 63 + flag 21 = 210.
XI_DIM = 3 * fourier_dim(3) + fourier_dim(1)
#: Width of C = [F | P] for F = 64: 64 + 210 = 274.
COND_DIM = FEAT_DIM + XI_DIM


def fourier_embed(x: Tensor, n_freqs: int = N_FREQS, include_input: bool = True) -> Tensor:
    """NeRF/RPF Fourier features of the last axis of ``x``.

    Args:
        x: ``(..., d)``.
        n_freqs: number of octaves; frequencies are ``2^0 .. 2^(n_freqs-1)`` (no factor pi).
        include_input: prepend the raw value (RPF does).

    Returns:
        ``(..., d + 2*d*n_freqs)`` in float32 (computed in float32 even under autocast: the high
        bands are meaningless in bf16), laid out ``[x | sin f0 x | cos f0 x | sin f1 x | ...]``.
    """
    xf = x.float()
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=torch.float32)  # (n,)
    ang = xf.unsqueeze(-2) * freqs.unsqueeze(-1)  # (..., n, d)
    sc = torch.stack((torch.sin(ang), torch.cos(ang)), dim=-2)  # (..., n, 2, d)
    sc = sc.flatten(-3)  # (..., 2*n*d)
    return torch.cat((xf, sc), dim=-1) if include_input else sc


class PositionalEncoder(nn.Module):
    """Xi: ``(coords, normals, x_t, flag) -> P`` of width 210 (no learnable parameters).

    Order of the blocks in ``P`` (the order the paper lists them)::

        P = [ff(coords) 63 | ff(normals) 63 | ff(x_t) 63 | ff(flag) 21]

    ``coords`` are the *input* point positions (Q in the model frame, T in the observed frame),
    ``x_t`` the current noisy positions of the flow, ``flag`` 0 for Q and 1 for T.

    Only the ``x_t`` block changes between Euler steps; :meth:`static` and :meth:`dynamic` give the two
    parts separately so that :class:`flose.flow.dit.FlowDiT` can project the static part once.
    """

    def __init__(self, n_freqs: int = N_FREQS):
        super().__init__()
        self.n_freqs = n_freqs
        self.vec_dim = fourier_dim(3, n_freqs)
        self.scalar_dim = fourier_dim(1, n_freqs)
        self.out_dim = 3 * self.vec_dim + self.scalar_dim
        v = self.vec_dim
        self.slices = {
            "coords": slice(0, v),
            "normals": slice(v, 2 * v),
            "noisy": slice(2 * v, 3 * v),
            "flag": slice(3 * v, 3 * v + self.scalar_dim),
        }

    def embed(self, x: Tensor) -> Tensor:
        return fourier_embed(x, self.n_freqs)

    def dynamic(self, x_t: Tensor) -> Tensor:
        """Encoding of the noisy coordinates only: ``(B, M, 3) -> (B, M, 63)``."""
        return self.embed(x_t)

    def static(self, coords: Tensor, normals: Tensor, flag: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Encodings of the step-independent attributes: ``(ff(coords), ff(normals), ff(flag))``."""
        if flag.dim() == coords.dim() - 1:
            flag = flag.unsqueeze(-1)
        return self.embed(coords), self.embed(normals), self.embed(flag.to(coords.dtype))

    def forward(self, coords: Tensor, normals: Tensor, x_t: Tensor, flag: Tensor) -> Tensor:
        """``coords, normals, x_t`` ``(B, M, 3)``, ``flag`` ``(B, M, 1)`` or ``(B, M)`` -> ``(B, M, 210)``."""
        for name, a in (("coords", coords), ("normals", normals), ("x_t", x_t)):
            if a.shape[-1] != 3:
                raise ValueError(f"{name} must end in 3, got {tuple(a.shape)}")
        ec, en, ef = self.static(coords, normals, flag)
        return torch.cat((ec, en, self.dynamic(x_t), ef), dim=-1)


def l2_normalize(x: Tensor, eps: float = 1e-8) -> Tensor:
    """Per-point (last axis) unit L2 norm; rows with norm < eps come out as (near) zero, never NaN."""
    return Fn.normalize(x, p=2.0, dim=-1, eps=eps)


def fuse_features(
    O: Tensor | None,
    S: Tensor | None,
    use_overlap: bool = True,
    use_appearance: bool = True,
    eps: float = 1e-8,
) -> Tensor:
    """``F = norm(norm(O) + norm(S))`` with per-point L2 norms (paper eq. in "Feature encoding").

    Ablation switches (paper, LM-O: appearance only / overlap only / both): a switched-off input is
    replaced by zeros *before* the final norm, so ``use_overlap=False`` gives ``F = norm(S)`` and
    ``use_appearance=False`` gives ``F = norm(O)``; both off gives ``F = 0`` (the flow model then sees
    positions only, like plain RPF). A switched-off input may be passed as ``None``. The two inputs must
    have the same shape ``(..., F)``; the output has that shape, in the promoted dtype of the inputs.
    """
    ref = O if O is not None else S
    if ref is None:
        raise ValueError("fuse_features needs at least one of O, S (for the output shape)")
    if use_overlap and O is None:
        raise ValueError("use_overlap=True but O is None")
    if use_appearance and S is None:
        raise ValueError("use_appearance=True but S is None")
    if O is not None and S is not None and O.shape != S.shape:
        raise ValueError(f"O and S shapes differ: {tuple(O.shape)} vs {tuple(S.shape)}")
    acc = torch.zeros_like(ref)
    if use_overlap:
        acc = acc + l2_normalize(O, eps)
    if use_appearance:
        acc = acc + l2_normalize(S, eps)
    if not (use_overlap or use_appearance):
        return acc
    return l2_normalize(acc, eps)


def build_condition(F: Tensor, P: Tensor) -> Tensor:
    """``C = [F | P]``: ``(B, M, Fdim)`` and ``(B, M, H)`` -> ``(B, M, Fdim + H)``.

    With the paper's ``Fdim = 64`` and ``H = 210`` this is 274 wide (RPF's projection input: 64 + 210).
    ``P`` must have been built with the *current* ``x_t``; see ``FlowDiT.prepare`` for the cached path.
    """
    if F.shape[:-1] != P.shape[:-1]:
        raise ValueError(f"F and P leading shapes differ: {tuple(F.shape)} vs {tuple(P.shape)}")
    dt = torch.promote_types(F.dtype, P.dtype)
    return torch.cat((F.to(dt), P.to(dt)), dim=-1)


def make_flag(
    batch: int,
    n_query: int,
    n_target: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Part flag ``(B, n_query + n_target, 1)``: 0 on the query (anchor) rows, 1 on the target rows."""
    f = torch.ones(batch, n_query + n_target, 1, device=device, dtype=dtype)
    f[:, :n_query] = 0
    return f


def stack_parts(q: Tensor, t: Tensor) -> Tensor:
    """Stack per-part tensors ``(B, N_q, .)`` and ``(B, N_t, .)`` into the flow layout ``(B, N_q + N_t, .)``."""
    if q.shape[0] != t.shape[0] or q.shape[2:] != t.shape[2:]:
        raise ValueError(f"cannot stack {tuple(q.shape)} and {tuple(t.shape)}")
    return torch.cat((q, t), dim=1)
