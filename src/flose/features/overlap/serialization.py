"""Space-filling-curve serialisation of voxel grids (the ordering behind PTv3's patch attention).

Point Transformer V3 (Wu et al., CVPR 2024) turns an unordered point cloud into a sequence by sorting
its voxels along a space-filling curve and then attends within fixed-size chunks of that sequence.
It uses four orders: z-order (Morton), Hilbert, and the "transposed" variants of both, obtained by
swapping the x and y axes before encoding. This module implements them as vectorised integer bit
manipulation in torch (int64), independently of Pointcept's code:

* z-order: bit interleaving by "magic number" spreading (each coordinate's bits moved 3 apart);
* Hilbert: John Skilling's transform ("Programming the Hilbert curve", AIP Conf. Proc. 707, 2004),
  applied to whole coordinate tensors with ``torch.where`` instead of per-point branches, followed by
  the same interleaving.

Codes of a cloud live in the low ``3 * depth`` bits; the cloud (batch) index is put above them
(``cloud << 3 * depth | code``) so one sort orders a whole batch cloud by cloud, as PTv3 does.

All functions take integer grid coordinates ``(M, 3)`` with ``0 <= coord < 2 ** depth`` and
``1 <= depth <= 16`` (48 code bits; the cloud index gets the 15 bits above).
"""

from __future__ import annotations

import torch

ORDERS: tuple[str, ...] = ("z", "z-trans", "hilbert", "hilbert-trans")
MAX_DEPTH = 16

# Masks for spreading the low 21 bits of an integer so that bit i lands on bit 3 i.
_SPREAD = (
    (32, 0x1F00000000FFFF),
    (16, 0x1F0000FF0000FF),
    (8, 0x100F00F00F00F00F),
    (4, 0x10C30C30C30C30C3),
    (2, 0x1249249249249249),
)


def _spread3(v: torch.Tensor) -> torch.Tensor:
    """Insert two zero bits between consecutive bits of ``v`` (low 21 bits used)."""
    v = v & 0x1FFFFF
    for shift, mask in _SPREAD:
        v = (v | (v << shift)) & mask
    return v


def _compact3(v: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`_spread3`: keep every third bit of ``v`` and pack them."""
    v = v & 0x1249249249249249
    v = (v ^ (v >> 2)) & 0x10C30C30C30C30C3
    v = (v ^ (v >> 4)) & 0x100F00F00F00F00F
    v = (v ^ (v >> 8)) & 0x1F0000FF0000FF
    v = (v ^ (v >> 16)) & 0x1F00000000FFFF
    v = (v ^ (v >> 32)) & 0x1FFFFF
    return v


def _interleave(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Morton interleave with x as the most significant axis of every bit triple."""
    return (_spread3(x) << 2) | (_spread3(y) << 1) | _spread3(z)


def _deinterleave(code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return _compact3(code >> 2), _compact3(code >> 1), _compact3(code)


def _check(grid: torch.Tensor, depth: int) -> torch.Tensor:
    if grid.ndim != 2 or grid.shape[-1] != 3:
        raise ValueError(f"grid must be (M, 3), got {tuple(grid.shape)}")
    if not 1 <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be in [1, {MAX_DEPTH}], got {depth}")
    if grid.is_floating_point():
        raise TypeError("grid coordinates must be integers")
    return grid.long()


def z_order_encode(grid: torch.Tensor, depth: int = MAX_DEPTH) -> torch.Tensor:
    """Morton (z-order) code of integer grid coordinates ``(M, 3)`` -> ``(M,)`` int64."""
    g = _check(grid, depth)
    return _interleave(g[:, 0], g[:, 1], g[:, 2])


def z_order_decode(code: torch.Tensor, depth: int = MAX_DEPTH) -> torch.Tensor:
    """Inverse of :func:`z_order_encode` -> ``(M, 3)`` int64."""
    code = code.long() & ((1 << (3 * depth)) - 1)
    return torch.stack(_deinterleave(code), dim=-1)


def hilbert_encode(grid: torch.Tensor, depth: int = MAX_DEPTH) -> torch.Tensor:
    """Hilbert code of integer grid coordinates ``(M, 3)`` in a ``2**depth`` cube -> ``(M,)`` int64.

    Skilling's "axes to transpose" step, vectorised: for every bit plane Q from the top, where the
    axis-i bit is set the lower bits of axis 0 are inverted, else the lower bits of axes 0 and i
    are exchanged; then a Gray encoding across axes. The transposed result is Morton-interleaved.
    """
    g = _check(grid, depth)
    x = [g[:, 0].clone(), g[:, 1].clone(), g[:, 2].clone()]
    q = 1 << (depth - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            _hilbert_flip(x, i, q, p)
        q >>= 1
    x[1] = x[1] ^ x[0]
    x[2] = x[2] ^ x[1]
    t = torch.zeros_like(x[2])
    q = 1 << (depth - 1)
    while q > 1:
        t = torch.where((x[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    return _interleave(x[0] ^ t, x[1] ^ t, x[2] ^ t)


def _hilbert_flip(x: list, i: int, q: int, p: int) -> None:
    """One invert/exchange step of Skilling's transform on axis ``i`` at bit ``q`` (``p = q - 1``), in place;
    its own inverse, so encode and decode share it (in opposite axis/bit orders)."""
    bit = (x[i] & q) != 0
    if i == 0:
        x[0] = torch.where(bit, x[0] ^ p, x[0])
    else:
        t = (x[0] ^ x[i]) & p
        x[0] = torch.where(bit, x[0] ^ p, x[0] ^ t)
        x[i] = torch.where(bit, x[i], x[i] ^ t)


def hilbert_decode(code: torch.Tensor, depth: int = MAX_DEPTH) -> torch.Tensor:
    """Inverse of :func:`hilbert_encode` -> ``(M, 3)`` int64."""
    code = code.long() & ((1 << (3 * depth)) - 1)
    x = list(_deinterleave(code))
    n = 2 << (depth - 1)
    t = x[2] >> 1
    x[2] = x[2] ^ x[1]
    x[1] = x[1] ^ x[0]
    x[0] = x[0] ^ t
    q = 2
    while q != n:
        p = q - 1
        for i in (2, 1, 0):
            _hilbert_flip(x, i, q, p)
        q <<= 1
    return torch.stack(x, dim=-1)


_TRANS = [1, 0, 2]  # "transposed" variants swap the x and y axes (as PTv3)


def encode(
    grid: torch.Tensor, cloud: torch.Tensor | None = None, depth: int = MAX_DEPTH, order: str = "z"
) -> torch.Tensor:
    """Serialisation code of grid cells ``(M, 3)`` for one of :data:`ORDERS`.

    ``cloud`` (M,) puts the cloud/batch index above the ``3 * depth`` code bits, so sorting the codes
    groups points cloud by cloud and orders each cloud along the curve.
    """
    if order == "z":
        code = z_order_encode(grid, depth)
    elif order == "z-trans":
        code = z_order_encode(grid[:, _TRANS], depth)
    elif order == "hilbert":
        code = hilbert_encode(grid, depth)
    elif order == "hilbert-trans":
        code = hilbert_encode(grid[:, _TRANS], depth)
    else:
        raise ValueError(f"unknown order {order!r}; expected one of {ORDERS}")
    if cloud is not None:
        if int(cloud.max()) >= 1 << (63 - 3 * depth):
            raise ValueError("too many clouds for the code width")
        code = (cloud.long() << (3 * depth)) | code
    return code


def decode(code: torch.Tensor, depth: int = MAX_DEPTH, order: str = "z") -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`encode` -> ``(grid (M, 3), cloud (M,))``."""
    cloud = code.long() >> (3 * depth)
    if order == "z":
        grid = z_order_decode(code, depth)
    elif order == "z-trans":
        grid = z_order_decode(code, depth)[:, _TRANS]
    elif order == "hilbert":
        grid = hilbert_decode(code, depth)
    elif order == "hilbert-trans":
        grid = hilbert_decode(code, depth)[:, _TRANS]
    else:
        raise ValueError(f"unknown order {order!r}; expected one of {ORDERS}")
    return grid, cloud
