"""Overlap-aware point encoder Phi (pipeline step 2): a PointTransformerV3-style U-Net in pure PyTorch.

What it computes
----------------
Input: one *sample* = two point clouds with unit normals, ``Q`` (N points on the object model surface,
model frame) and ``T`` (points lifted from the depth image, camera frame), both normalised (centred and
divided by the object diameter) but in *different, unaligned* frames. Output: per-point hidden features
``O`` (F = 64) for both clouds and, from the RPF overlap head ``LayerNorm(64) -> Linear(64, 16) -> ReLU
-> Linear(16, 1)``, one logit per point: "this point of Q has a point of T^r within eps" (and vice versa),
trained with BCE (phase 1). At inference the head is dropped: :meth:`OverlapEncoder.features`.

Architecture (faithful in spirit to PTv3 / the RPF ``PointTransformerV3Objcentric`` encoder)
-------------------------------------------------------------------------------------------
* **Serialisation.** Each cloud is quantised on a grid (``grid_size``, normalised units; the origin is the
  cloud's own minimum corner, so the grid does not depend on the rest of the batch). Every level is
  serialised along four space-filling curves (z, z-trans, Hilbert, Hilbert-trans;
  :mod:`flose.features.serialization`), with the cloud index in the high bits of the code.
* **Patch attention.** For a block, points are sorted by one order, each cloud's sequence is cut into
  patches of ``patch_size`` (the last one padded; pads are masked out of the keys, so their content cannot
  leak), and multi-head attention runs inside patches with ``scaled_dot_product_attention``. Blocks cycle
  through the orders with a counter that runs over the whole network (so consecutive blocks always use
  different orders, also across stages); in training each level's order list is randomly permuted on every
  forward pass (PTv3's order shuffling). Ties in the level-0 codes (several points in one voxel) are broken
  by the exact coordinates and normals, never by input position: the encoder is permutation-equivariant.
* **Conditional positional encoding (xCPE).** PTv3 uses a 3x3x3 submanifold sparse conv (spconv) ->
  Linear -> LayerNorm, added to the residual. Here :class:`VoxelConv` is a submanifold voxel conv in pure
  torch: voxel keys (cloud, x, y, z) are packed into int64 and sorted once per level, the 27 neighbours of
  every voxel are found with ``searchsorted``, and the conv is spconv's gather -> one GEMM per kernel
  offset (occupied pairs only) -> ``index_add_``. Where several level-0 points share a voxel, the conv
  reads voxel means and its output is broadcast back to the points (the residual keeps points distinct).
  The stem is the same conv with a 5x5x5 kernel (PTv3's embedding) plus a per-point linear term, so
  co-voxel points stay distinguishable. One deviation from PTv3: the gain of the CPE's LayerNorm starts at
  zero (``cpe_zero_init``), so each block's CPE branch starts silent instead of adding a unit-variance
  random vector to the residual stream; on the toy task this roughly doubled the learning speed of short
  CPU trainings (AUC 0.82-0.91 vs 0.55-0.75 after 100 steps).
* **Grid pooling / unpooling.** ``coords // stride`` -> ``torch.unique`` -> ``scatter_reduce`` (max) of
  projected features (Linear -> reduce -> norm -> GELU), as PTv3's ``SerializedPooling`` (whose
  ``code >> 3`` is the same parent voxel). Unpooling maps coarse features back through the inverse
  indices and adds the projected skip connection (PTv3's ``SerializedUnpooling``).
* **Cross-cloud exchange (design choice).** The PTv3 blocks (attention *and* CPE) work within each cloud.
  Q's label depends on which part of the object T shows, so after the blocks of the coarse encoder
  stage(s) (``cross_stages``) and optionally decoder stages (``dec_cross_stages``) we add
  :class:`CrossCloudBlock` layers: pre-norm transformer blocks (attention + MLP) whose attention is global
  over all tokens of the sample at that level, Q and T together. ``cross_mode="cross"`` (default) masks
  it to *cross-attention*: Q tokens attend to all T tokens and T tokens to all Q tokens (within-cloud
  context is already provided by the PTv3 blocks); ``cross_mode="joint"`` is plain self-attention over
  the concatenation. A learned Q/T embedding (init std 1) is added to the attention input so that the
  two clouds are told apart from the first step. At the coarse levels a cloud has tens to a few hundred
  tokens, so global attention is cheap; the decoder carries the exchanged context to every point. (RPF
  instead serialises the union of all parts of an object, which makes sense when parts share a frame; Q
  and T do not, so proximity across clouds would be meaningless here.) "cross" and "joint" were within
  noise of each other on the toy task; "cross" was ahead in 2 of 3 paired runs.

Conventions
-----------
Batched API: ``forward(q_xyz (B, Nq, 3), q_nrm, t_xyz (B, Nt, 3), t_nrm)``; internally the batch is one
flat point list with cloud ids ``2 b`` (Q of sample b) and ``2 b + 1`` (T of sample b). Outputs are
float32 whatever the autocast dtype. Randomness (order shuffling, drop path) only in training mode and
from the global torch RNG, so eval mode is deterministic.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from .serialization import MAX_DEPTH, ORDERS, encode

__all__ = [
    "OverlapEncoderConfig",
    "OverlapEncoder",
    "preset",
    "overlap_labels",
    "overlap_loss",
    "overlap_f1",
    "count_parameters",
    "make_toy_overlap_batch",
    "serialized_patch_attention",
    "PatchIndex",
    "Level",
    "build_levels",
    "VoxelConv",
    "SerializedAttention",
    "Block",
    "CrossCloudBlock",
    "GridPooling",
    "GridUnpooling",
]


# --------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OverlapEncoderConfig:
    """Settings of :class:`OverlapEncoder`. Lengths are in normalised units (object diameter = 1).

    ``enc_*`` have one entry per encoder stage (stage 0 = finest), ``stride`` one per pooling between
    stages, ``dec_*`` one per decoder stage (``dec_*[s]`` is the decoder stage that returns to level s);
    the output feature size F is ``dec_channels[0]``.
    """

    in_channels: int = 6  # xyz + normal
    grid_size: float = 0.02
    serial_depth: int = MAX_DEPTH  # bits per axis of the level-0 codes (fixed: see build_levels)
    orders: tuple[str, ...] = ORDERS
    shuffle_orders: bool = True
    stride: tuple[int, ...] = (2, 2)
    enc_depths: tuple[int, ...] = (1, 1, 2)
    enc_channels: tuple[int, ...] = (32, 64, 128)
    enc_num_heads: tuple[int, ...] = (2, 4, 8)
    enc_patch_size: tuple[int, ...] = (64, 64, 64)
    dec_depths: tuple[int, ...] = (1, 1)
    dec_channels: tuple[int, ...] = (64, 64)
    dec_num_heads: tuple[int, ...] = (4, 4)
    dec_patch_size: tuple[int, ...] = (64, 64)
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    drop_path: float = 0.0
    stem_kernel: int = 5
    cpe_kernel: int = 3
    norm: Literal["bn", "ln"] = "bn"  # norm of stem / pooling / unpooling (PTv3: BatchNorm1d)
    bn_momentum: float = 0.1
    pool_reduce: Literal["max", "mean"] = "max"
    cross_stages: tuple[int, ...] = (2,)  # encoder stages followed by cross-cloud (Q<->T) blocks
    dec_cross_stages: tuple[int, ...] = ()  # decoder stages followed by cross-cloud blocks
    cross_depth: int = 1  # cross-cloud blocks per listed stage
    cross_mode: Literal["joint", "cross"] = "cross"  # cross: Q<->T attention only; joint: over Q+T
    side_embed_std: float = 1.0  # init std of the learned Q/T embedding added in cross-cloud blocks
    head_hidden: int = 16
    # phase-1 correspondence term (not in the paper, 0 = the paper's BCE only): weight of an InfoNCE loss that
    # makes O of a target point match O of the query points at its true model position (soft targets
    # exp(-d^2 / 2 sigma^2), d in diameters; cosine similarity / temperature), so that O carries
    # correspondence, not only overlap, into the flow's conditioning
    match_weight: float = 0.0
    match_sigma: float = 0.05
    match_temperature: float = 0.1
    cpe_zero_init: bool = True  # start the xCPE branch at zero (its LayerNorm gain = 0); see module doc

    @property
    def num_stages(self) -> int:
        return len(self.enc_depths)

    @property
    def out_channels(self) -> int:
        """F, the size of the per-point hidden features O."""
        return self.dec_channels[0]

    def validate(self) -> "OverlapEncoderConfig":
        s = self.num_stages
        for name in ("enc_channels", "enc_num_heads", "enc_patch_size"):
            if len(getattr(self, name)) != s:
                raise ValueError(f"{name} needs {s} entries")
        if len(self.stride) != s - 1:
            raise ValueError(f"stride needs {s - 1} entries")
        for name in ("dec_depths", "dec_channels", "dec_num_heads", "dec_patch_size"):
            if len(getattr(self, name)) != s - 1:
                raise ValueError(f"{name} needs {s - 1} entries")
        for c, h in zip(self.enc_channels + self.dec_channels, self.enc_num_heads + self.dec_num_heads):
            if c % h:
                raise ValueError(f"channels {c} not divisible by heads {h}")
        if any(k % 2 == 0 or k > 5 for k in (self.stem_kernel, self.cpe_kernel)):
            raise ValueError("kernels must be odd and <= 5")
        if any(st < 1 for st in self.stride):
            raise ValueError("strides must be >= 1")
        if not all(o in ORDERS for o in self.orders):
            raise ValueError(f"orders must be among {ORDERS}")
        if any(not 0 <= c < s for c in self.cross_stages) or any(
            not 0 <= c < s - 1 for c in self.dec_cross_stages
        ):
            raise ValueError("cross stage index out of range")
        if not self.cross_stages and not self.dec_cross_stages:
            raise ValueError("at least one cross-cloud stage is required (Q must see T)")
        if self.grid_size <= 0:
            raise ValueError("grid_size must be positive")
        return self

    def replace(self, **kw) -> "OverlapEncoderConfig":
        return replace(self, **kw).validate()

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def preset(name: str) -> "OverlapEncoderConfig":
        return preset(name)


def preset(name: str) -> OverlapEncoderConfig:
    """Named configurations.

    * ``"cpu"``: 3 stages (32, 64, 128), depths (1, 1, 2), heads (2, 4, 8), decoder (64, 64) x 1 block,
      patch 64, strides 2, grid 0.02, cross-cloud blocks after encoder stages 1 and 2 and decoder stage 1
      (2.2 M parameters). Meant for N = 512-1024 on 2 CPU cores; for sparser clouds raise ``grid_size``
      to about the point spacing (e.g. 0.05 at N = 128).
    * ``"paper"``: PTv3 as configured by RPF (``ptv3_object.yaml``): channels 32-64-128-256-512,
      depths (2, 2, 2, 6, 2), heads (2, 4, 8, 16, 32), decoder (64, 64, 128, 256) x 2 blocks with heads
      (4, 4, 8, 16), patch 1024, strides 2, drop path 0.3, grid 0.02, BatchNorm momentum 0.01 -- plus
      cross-cloud blocks after the two coarsest encoder stages (50.1 M parameters).
    """
    if name == "cpu":
        return OverlapEncoderConfig(cross_stages=(1, 2), dec_cross_stages=(1,)).validate()
    if name == "paper":
        return OverlapEncoderConfig(
            grid_size=0.02,
            stride=(2, 2, 2, 2),
            enc_depths=(2, 2, 2, 6, 2),
            enc_channels=(32, 64, 128, 256, 512),
            enc_num_heads=(2, 4, 8, 16, 32),
            enc_patch_size=(1024,) * 5,
            dec_depths=(2, 2, 2, 2),
            dec_channels=(64, 64, 128, 256),
            dec_num_heads=(4, 4, 8, 16),
            dec_patch_size=(1024,) * 4,
            drop_path=0.3,
            bn_momentum=0.01,
            cross_stages=(3, 4),
            dec_cross_stages=(),
        ).validate()
    raise ValueError(f"unknown preset {name!r} (expected 'cpu' or 'paper')")


# --------------------------------------------------------------------------------------------------
# Levels: grid coordinates, serialisation, neighbour tables, pooling maps (no gradients)
# --------------------------------------------------------------------------------------------------

_KEY_PAD = 2  # coordinate offset inside voxel keys so that +-2 neighbour offsets never go negative
_FIELD = 16  # bits per coordinate inside a voxel key; the cloud id sits above 48 bits


def _voxel_keys(cloud: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    g = grid + _KEY_PAD
    return (cloud << (3 * _FIELD)) | (g[:, 0] << (2 * _FIELD)) | (g[:, 1] << _FIELD) | g[:, 2]


def _unpack_keys(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    m = (1 << _FIELD) - 1
    grid = torch.stack([(keys >> (2 * _FIELD)) & m, (keys >> _FIELD) & m, keys & m], dim=-1) - _KEY_PAD
    return keys >> (3 * _FIELD), grid


def _neighbour_table(ukeys: torch.Tensor, kernel: int) -> torch.Tensor:
    """For sorted unique voxel keys (V,), the index of each of the kernel**3 neighbours, or V if empty."""
    r = kernel // 2
    d = torch.arange(-r, r + 1, device=ukeys.device)
    dx, dy, dz = torch.meshgrid(d, d, d, indexing="ij")
    offs = ((dx << (2 * _FIELD)) + (dy << _FIELD) + dz).reshape(-1)
    query = ukeys[:, None] + offs[None, :]
    pos = torch.searchsorted(ukeys, query).clamp_(max=ukeys.numel() - 1)
    hit = ukeys[pos] == query
    return torch.where(hit, pos, torch.full_like(pos, ukeys.numel()))


def _exclusive_cumsum(x: torch.Tensor) -> torch.Tensor:
    return torch.cumsum(x, 0) - x


@dataclass
class PatchIndex:
    """Where each point goes in a padded (P, K) group layout, and back.

    ``gather`` (P*K,) holds point indices, ``num_points`` (a dummy pad row) at padded slots; ``slot`` (M,)
    is the position of each point in the flattened layout. The first ``num_full`` groups have no padding;
    ``valid`` (P - num_full, K) is False at the pads of the others (None when there are none).
    """

    gather: torch.Tensor
    slot: torch.Tensor
    valid: torch.Tensor | None
    num_groups: int
    num_full: int
    group_size: int
    num_points: int


def _group_index(group: torch.Tensor, rank: torch.Tensor, perm: torch.Tensor, counts: torch.Tensor, k: int) -> PatchIndex:
    """Patch layout: sorted position i (point ``perm[i]``, group ``group[i]``, rank in group ``rank[i]``)
    goes to patch ``first_patch[group] + rank // k``, column ``rank % k``; then full patches are moved
    first so that only the partial ones need an attention mask."""
    m = perm.numel()
    dev = perm.device
    npatch = (counts + k - 1) // k
    pstart = _exclusive_cumsum(npatch)
    num_patches = int(npatch.sum())
    slot_sorted = (pstart[group] + torch.div(rank, k, rounding_mode="floor")) * k + rank % k
    gather = torch.full((num_patches * k,), m, dtype=torch.long, device=dev)
    gather[slot_sorted] = perm
    valid = (gather < m).view(num_patches, k)
    full = valid.all(1)
    num_full = int(full.sum())
    reorder = torch.cat([torch.nonzero(full).squeeze(1), torch.nonzero(~full).squeeze(1)])
    gather = gather.view(num_patches, k)[reorder].reshape(-1)
    valid = valid[reorder]
    slot = torch.empty(m, dtype=torch.long, device=dev)
    pos = torch.arange(num_patches * k, device=dev)[valid.reshape(-1)]
    slot[gather[pos]] = pos
    part = valid[num_full:]
    return PatchIndex(gather, slot, part if part.numel() else None, num_patches, num_full, k, m)


class Level:
    """One resolution level of a flattened batch (built by :func:`build_levels`, no gradients).

    Attributes: ``cloud`` (M,) cloud id, ``grid`` (M, 3) integer voxel coords, ``counts``/``starts`` (C,)
    per cloud, ``side`` (M,) 0 for Q / 1 for T, ``orders`` list of (M,) permutations (one per
    serialisation order, possibly shuffled), ``vox_inv`` (M,) point -> voxel (level 0 only; None when the
    points are the voxels), ``ukeys`` sorted voxel keys, ``pool_inv`` (M,) point -> parent at the next level.
    """

    def __init__(self, cloud, grid, ukeys, vox_inv, num_clouds, depth):
        self.cloud = cloud
        self.grid = grid
        self.ukeys = ukeys
        self.vox_inv = vox_inv
        self.depth = depth
        self.num_clouds = num_clouds
        self.num_points = cloud.numel()
        self.num_voxels = ukeys.numel()
        self.counts = torch.bincount(cloud, minlength=num_clouds)
        self.starts = _exclusive_cumsum(self.counts)
        self.side = cloud & 1
        self.max_count = int(self.counts.max())
        self.orders: list[torch.Tensor] = []
        self.pool_inv: torch.Tensor | None = None
        self._nbr: dict[int, torch.Tensor] = {}
        self._pairs: dict[int, tuple] = {}
        self.vox_counts = None if vox_inv is None else torch.bincount(vox_inv, minlength=self.num_voxels).clamp_(min=1)
        self._patch: dict[tuple[int, int], PatchIndex] = {}
        self._joint: PatchIndex | None = None
        self._joint_masks: dict[str, torch.Tensor | None] = {}

    def neighbours(self, kernel: int) -> torch.Tensor:
        """(V, kernel**3) index of each voxel's neighbours (V where empty)."""
        if kernel not in self._nbr:
            self._nbr[kernel] = _neighbour_table(self.ukeys, kernel)
        return self._nbr[kernel]

    @torch.no_grad()
    def conv_pairs(self, kernel: int):
        """Occupied (input voxel, output voxel) pairs grouped by kernel offset: ``(in_idx (E,),
        out_idx (E,), [(offset, start, end), ...])``."""
        if kernel not in self._pairs:
            nbr = self.neighbours(kernel)
            occ = (nbr < self.num_voxels).T  # (taps, V)
            t_idx, v_idx = torch.nonzero(occ, as_tuple=True)  # sorted by tap, then voxel
            in_idx = nbr[v_idx, t_idx]
            ends = torch.cumsum(occ.sum(1), 0).tolist()
            taps, start = [], 0
            for t, end in enumerate(ends):
                if end > start:
                    taps.append((t, start, end))
                start = end
            self._pairs[kernel] = (in_idx, v_idx, taps)
        return self._pairs[kernel]

    @torch.no_grad()
    def patch_index(self, order_slot: int, patch_size: int) -> PatchIndex:
        """Patches of ``patch_size`` consecutive points (per cloud) along order ``order_slot``."""
        k = max(1, min(patch_size, self.max_count))
        key = (order_slot % len(self.orders), k)
        if key not in self._patch:
            perm = self.orders[key[0]]
            group = self.cloud[perm]
            rank = torch.arange(self.num_points, device=perm.device) - self.starts[group]
            self._patch[key] = _group_index(group, rank, perm, self.counts, k)
        return self._patch[key]

    @torch.no_grad()
    def joint_mask(self, mode: str) -> torch.Tensor | None:
        """(B, 1, L, L) attention mask of the joint layout: keys must be real points, and for
        ``mode="cross"`` of the other cloud."""
        idx = self.joint_index()
        if mode not in self._joint_masks:
            b, l = idx.num_groups, idx.group_size
            valid = (idx.gather < self.num_points).view(b, l)
            if mode == "joint":
                mask = None if bool(valid.all()) else valid[:, None, None, :]
            else:
                side = torch.cat([self.side, self.side.new_ones(1) * 2])[idx.gather].view(b, l)
                mask = (side[:, :, None] != side[:, None, :]) & valid[:, None, :]
                mask = (mask | ~valid[:, :, None])[:, None]  # pad queries: anything (discarded)
            self._joint_masks[mode] = mask
        return self._joint_masks[mode]

    @torch.no_grad()
    def joint_index(self) -> PatchIndex:
        """One group per sample holding all its Q and T points (clouds 2b and 2b+1 are contiguous)."""
        if self._joint is None:
            counts = self.counts.view(-1, 2).sum(1)
            perm = torch.arange(self.num_points, device=self.cloud.device)
            group = self.cloud >> 1
            rank = perm - self.starts[2 * group]
            self._joint = _group_index(group, rank, perm, counts, int(counts.max()))
        return self._joint


def _lexsort(keys: list[torch.Tensor]) -> torch.Tensor:
    """Permutation sorting by keys[0], then keys[1], ... (stable passes from the last key)."""
    idx = torch.arange(keys[0].numel(), device=keys[0].device)
    for k in reversed(keys):
        idx = idx[torch.argsort(k[idx], stable=True)]
    return idx


@torch.no_grad()
def build_levels(
    xyz: torch.Tensor,
    nrm: torch.Tensor,
    cloud: torch.Tensor,
    num_clouds: int,
    cfg: OverlapEncoderConfig,
    shuffle: bool = False,
) -> list[Level]:
    """Grid coordinates, serialisation orders, voxel keys and pooling maps for every level.

    The level-0 origin is each cloud's own minimum corner and the code depth is fixed
    (``cfg.serial_depth``, minus log2 of the strides at coarser levels) rather than fitted to the batch:
    a sample's serialisation therefore never depends on the other samples of the batch.
    """
    xyz = xyz.float()
    cloud = cloud.long()
    cmin = torch.full((num_clouds, 3), float("inf"), device=xyz.device).scatter_reduce(
        0, cloud[:, None].expand(-1, 3), xyz, "amin", include_self=True
    )
    grid = torch.floor((xyz - cmin[cloud]) / cfg.grid_size).long()
    depth = cfg.serial_depth
    limit = min(1 << depth, 1 << (_FIELD - 1))
    if int(grid.max()) >= limit:
        raise ValueError(
            f"cloud extent / grid_size = {int(grid.max())} cells exceeds the code range {limit}; "
            "normalise the clouds (diameter 1) or increase grid_size / serial_depth"
        )
    keys = _voxel_keys(cloud, grid)
    ukeys, vox_inv = torch.unique(keys, sorted=True, return_inverse=True)
    lvl = Level(cloud, grid, ukeys, vox_inv, num_clouds, depth)
    # Level 0: several points may share a voxel, i.e. a code: break ties by exact geometry, never by
    # input position, so that permuting the input permutes the output.
    nrm = nrm.float()
    tie = _lexsort([xyz[:, 0], xyz[:, 1], xyz[:, 2], nrm[:, 0], nrm[:, 1], nrm[:, 2]])
    for o in cfg.orders:
        code = encode(grid, cloud, depth, o)[tie]
        lvl.orders.append(tie[torch.argsort(code, stable=True)])
    levels = [lvl]
    for stride in cfg.stride:
        prev = levels[-1]
        keys = _voxel_keys(prev.cloud, torch.div(prev.grid, stride, rounding_mode="floor"))
        ukeys, inv = torch.unique(keys, sorted=True, return_inverse=True)
        prev.pool_inv = inv
        c, g = _unpack_keys(ukeys)
        depth = max(1, depth - int(math.floor(math.log2(stride))))
        lvl = Level(c, g, ukeys, None, num_clouds, depth)
        for o in cfg.orders:  # voxels are unique per cloud here: no ties
            lvl.orders.append(torch.argsort(encode(g, c, depth, o)))
        levels.append(lvl)
    if shuffle:
        for lvl in levels:
            perm = torch.randperm(len(lvl.orders)).tolist()
            lvl.orders = [lvl.orders[i] for i in perm]
    return levels


# --------------------------------------------------------------------------------------------------
# Layers
# --------------------------------------------------------------------------------------------------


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
    """PTv3 block: x += CPE(x); x += Attn(LN(x)) in serialised patches; x += MLP(LN(x))."""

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
    """Cross-cloud exchange: global attention over all Q and T tokens of each sample, + MLP."""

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


class _Stage(nn.Module):
    def __init__(self, blocks: list[nn.Module], cross: list[nn.Module], sample: nn.Module | None):
        super().__init__()
        self.sample = sample  # GridPooling (encoder) or GridUnpooling (decoder), or None
        self.blocks = nn.ModuleList(blocks)
        self.cross = nn.ModuleList(cross)


# --------------------------------------------------------------------------------------------------
# The encoder
# --------------------------------------------------------------------------------------------------


class OverlapEncoder(nn.Module):
    """Phi: PTv3-style U-Net over Q and T with joint Q+T attention at coarse levels, plus overlap head.

    ``forward(q_xyz, q_nrm, t_xyz, t_nrm)`` with (B, Nq, 3) / (B, Nt, 3) float tensors returns
    ``dict(o_q (B, Nq, F), o_t (B, Nt, F), logit_q (B, Nq), logit_t (B, Nt))``, all float32.
    ``features(...)`` returns ``(o_q, o_t)`` only (inference: the head is dropped).
    """

    def __init__(self, cfg: OverlapEncoderConfig | str = "cpu"):
        super().__init__()
        cfg = preset(cfg) if isinstance(cfg, str) else cfg.validate()
        self.cfg = cfg
        n_ord = len(cfg.orders)
        ch = cfg.enc_channels
        self.stem = VoxelConv(cfg.in_channels, ch[0], cfg.stem_kernel, bias=False, self_term=True)
        self.stem_norm = _norm(cfg.norm, ch[0], cfg.bn_momentum)
        self.stem_act = nn.GELU()
        counter = 0
        enc_dp = torch.linspace(0, cfg.drop_path, sum(cfg.enc_depths)).tolist()
        self.enc = nn.ModuleList()
        for s in range(cfg.num_stages):
            dps = enc_dp[sum(cfg.enc_depths[:s]) : sum(cfg.enc_depths[: s + 1])]
            blocks = []
            for i in range(cfg.enc_depths[s]):
                blocks.append(Block(ch[s], cfg.enc_num_heads[s], cfg.enc_patch_size[s], counter % n_ord, cfg, dps[i]))
                counter += 1
            cross = [CrossCloudBlock(ch[s], cfg.enc_num_heads[s], cfg) for _ in range(cfg.cross_depth if s in cfg.cross_stages else 0)]
            pool = GridPooling(ch[s - 1], ch[s], cfg) if s > 0 else None
            self.enc.append(_Stage(blocks, cross, pool))
        dec_ch = list(cfg.dec_channels) + [ch[-1]]
        dec_dp = torch.linspace(0, cfg.drop_path, max(1, sum(cfg.dec_depths))).tolist()
        self.dec = nn.ModuleList()  # self.dec[j] returns to level num_stages - 2 - j
        for s in reversed(range(cfg.num_stages - 1)):
            dps = dec_dp[sum(cfg.dec_depths[:s]) : sum(cfg.dec_depths[: s + 1])][::-1]
            blocks = []
            for i in range(cfg.dec_depths[s]):
                blocks.append(Block(dec_ch[s], cfg.dec_num_heads[s], cfg.dec_patch_size[s], counter % n_ord, cfg, dps[i]))
                counter += 1
            cross = [CrossCloudBlock(dec_ch[s], cfg.dec_num_heads[s], cfg) for _ in range(cfg.cross_depth if s in cfg.dec_cross_stages else 0)]
            self.dec.append(_Stage(blocks, cross, GridUnpooling(dec_ch[s + 1], ch[s], dec_ch[s], cfg)))
        f = cfg.out_channels
        self.head = nn.Sequential(nn.LayerNorm(f), nn.Linear(f, cfg.head_hidden), nn.ReLU(), nn.Linear(cfg.head_hidden, 1))
        for layer in (self.head[1], self.head[3]):  # as RPF's overlap head
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    @property
    def feature_dim(self) -> int:
        return self.cfg.out_channels

    # -- internals -------------------------------------------------------------------------------
    @staticmethod
    def _flatten(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return torch.cat([q, t], dim=1).reshape(-1, q.shape[-1])

    def _check(self, q_xyz, q_nrm, t_xyz, t_nrm):
        if q_xyz.ndim != 3 or q_xyz.shape[-1] != 3 or t_xyz.ndim != 3 or t_xyz.shape[-1] != 3:
            raise ValueError("q_xyz and t_xyz must be (B, N, 3)")
        if q_nrm.shape != q_xyz.shape or t_nrm.shape != t_xyz.shape:
            raise ValueError("normals must have the shape of their points")
        if q_xyz.shape[0] != t_xyz.shape[0]:
            raise ValueError("Q and T need the same batch size")
        if q_xyz.shape[1] == 0 or t_xyz.shape[1] == 0:
            raise ValueError("empty cloud")
        if not (torch.isfinite(q_xyz).all() and torch.isfinite(t_xyz).all()):
            raise ValueError("non-finite point coordinates")

    def _decode(self, q_xyz, q_nrm, t_xyz, t_nrm) -> tuple[torch.Tensor, torch.Tensor]:
        self._check(q_xyz, q_nrm, t_xyz, t_nrm)
        b, nq, nt = q_xyz.shape[0], q_xyz.shape[1], t_xyz.shape[1]
        dev = q_xyz.device
        xyz = self._flatten(q_xyz.float(), t_xyz.float())
        nrm = self._flatten(q_nrm.float(), t_nrm.float())
        side = (torch.arange(nq + nt, device=dev) >= nq).long()
        cloud = (2 * torch.arange(b, device=dev)[:, None] + side[None, :]).reshape(-1)
        shuffle = self.training and self.cfg.shuffle_orders
        levels = build_levels(xyz, nrm, cloud, 2 * b, self.cfg, shuffle=shuffle)

        x = self.stem(torch.cat([xyz, nrm], dim=-1), levels[0])
        x = self.stem_act(self.stem_norm(x))
        skips = []
        for s, stage in enumerate(self.enc):
            if stage.sample is not None:
                x = stage.sample(x, levels[s - 1], levels[s])
            for blk in stage.blocks:
                x = blk(x, levels[s])
            for blk in stage.cross:
                x = blk(x, levels[s])
            skips.append(x)
        for j, stage in enumerate(self.dec):
            s = self.cfg.num_stages - 2 - j
            x = stage.sample(x, skips[s], levels[s])
            for blk in stage.blocks:
                x = blk(x, levels[s])
            for blk in stage.cross:
                x = blk(x, levels[s])
        o = x.float().view(b, nq + nt, -1)
        return o[:, :nq], o[:, nq:]

    # -- public API ------------------------------------------------------------------------------
    def features(self, q_xyz, q_nrm, t_xyz, t_nrm) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point hidden features ``(o_q (B, Nq, F), o_t (B, Nt, F))`` (float32), no head."""
        return self._decode(q_xyz, q_nrm, t_xyz, t_nrm)

    def forward(self, q_xyz, q_nrm, t_xyz, t_nrm) -> dict[str, torch.Tensor]:
        o_q, o_t = self._decode(q_xyz, q_nrm, t_xyz, t_nrm)
        nq = o_q.shape[1]
        logits = self.head(torch.cat([o_q, o_t], dim=1)).squeeze(-1).float()
        return {"o_q": o_q, "o_t": o_t, "logit_q": logits[:, :nq], "logit_t": logits[:, nq:]}


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


# --------------------------------------------------------------------------------------------------
# Labels, loss, metrics
# --------------------------------------------------------------------------------------------------


@torch.no_grad()
def _nearest_distances(a: torch.Tensor, b: torch.Tensor, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance from every point of a (..., N, 3) to b (..., M, 3) and back, by chunked cdist."""
    d_a = []
    d_b = torch.full(b.shape[:-1], float("inf"), device=b.device, dtype=torch.float32)
    for i in range(0, a.shape[-2], chunk):
        d = torch.cdist(a[..., i : i + chunk, :].float(), b.float(), compute_mode="donot_use_mm_for_euclid_dist")
        d_a.append(d.min(dim=-1).values)
        d_b = torch.minimum(d_b, d.min(dim=-2).values)
    return torch.cat(d_a, dim=-1), d_b


@torch.no_grad()
def overlap_labels(
    q: torch.Tensor, t_r: torch.Tensor, eps: float, *, method: Literal["cdist", "kdtree"] = "cdist", chunk: int = 2048
) -> tuple[torch.Tensor, torch.Tensor]:
    """Overlap labels: ``y_q[i] = 1`` iff some point of ``t_r`` lies within ``eps`` of ``q[i]`` (<=), and
    ``y_t[j] = 1`` iff some point of ``q`` lies within ``eps`` of ``t_r[j]``.

    ``q`` (N, 3) and ``t_r`` (M, 3) must be in the same (model) frame -- T moved by the ground-truth pose --
    and the same units as ``eps`` (normalised: eps = 0.01 is 1 % of the diameter). Leading batch dims are
    allowed for ``method="cdist"`` (exact, chunked over q to bound memory). ``method="kdtree"`` uses scipy's
    cKDTree (CPU, for dataset preparation with large clouds). Returns float32 tensors in {0, 1}.
    """
    if q.shape[-1] != 3 or t_r.shape[-1] != 3:
        raise ValueError("points must be (..., 3)")
    if method == "kdtree":
        if q.ndim != 2 or t_r.ndim != 2:
            raise ValueError("kdtree labels take unbatched (N, 3) clouds")
        from scipy.spatial import cKDTree

        qn, tn = q.detach().cpu().double().numpy(), t_r.detach().cpu().double().numpy()
        d_q = torch.from_numpy(cKDTree(tn).query(qn, k=1)[0])
        d_t = torch.from_numpy(cKDTree(qn).query(tn, k=1)[0])
        return (d_q <= eps).float().to(q.device), (d_t <= eps).float().to(q.device)
    if method != "cdist":
        raise ValueError(f"unknown method {method!r}")
    d_q, d_t = _nearest_distances(q, t_r, chunk)
    return (d_q <= eps).float(), (d_t <= eps).float()


def overlap_loss(
    logits: torch.Tensor,
    labels: torch.Tensor,
    pos_weight: float | Literal["balanced"] | None = None,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean binary cross-entropy with logits (phase-1 loss; RPF uses the plain, unweighted mean).

    ``pos_weight`` multiplies the loss of positive points: None = 1 (RPF), a float, or ``"balanced"``
    = #negatives / #positives of this batch (clamped to [0.1, 10]; useful when the overlap is a small part
    of Q). ``mask`` (same shape, bool) restricts the mean to valid points.
    """
    labels = labels.to(logits.dtype)
    if mask is not None:
        logits, labels = logits[mask], labels[mask]
    pw = None
    if pos_weight == "balanced":
        pos = labels.sum()
        pw = ((labels.numel() - pos) / pos.clamp(min=1.0)).clamp(0.1, 10.0).detach()
    elif pos_weight is not None:
        pw = torch.as_tensor(float(pos_weight), dtype=logits.dtype, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits.float(), labels.float(), pos_weight=pw)


def correspondence_loss(
    o_q: torch.Tensor, o_t: torch.Tensor, q: torch.Tensor, t_r: torch.Tensor,
    y_q: torch.Tensor, y_t: torch.Tensor, sigma: float = 0.05, temperature: float = 0.1,
) -> torch.Tensor:
    """Symmetric soft InfoNCE between the features of Q and T at their true correspondences.

    o_q (B, Nq, F), o_t (B, Nt, F): encoder features; q (B, Nq, 3) query points and t_r (B, Nt, 3) the target
    points at their true position in the same (normalised, diameter = 1) query frame; y_q, y_t (B, N*) overlap
    labels. For each overlapping target point the target distribution over the query points is
    softmax(-d^2 / 2 sigma^2) of its distances to them, the prediction softmax(cos(o_t, o_q) / temperature);
    the loss is the cross-entropy between them, averaged over overlapping points, and the same from the query
    side. Points without overlap have no true partner: they add no term of their own and only compete as
    negatives in the others' softmax. Returns a scalar (0 without overlap). Not in the paper (its phase 1 is the
    BCE alone); the cpu preset adds it with weight 1 (``OverlapEncoderConfig.match_weight``).
    """
    fq = F.normalize(o_q.float(), dim=-1)
    ft = F.normalize(o_t.float(), dim=-1)
    logits = ft @ fq.transpose(1, 2) / temperature  # (B, Nt, Nq)
    d2 = torch.cdist(t_r.float(), q.float()).square()
    target = torch.softmax(-d2 / (2 * sigma**2), dim=-1)
    ce_t = -(target * torch.log_softmax(logits, dim=-1)).sum(-1)  # (B, Nt)
    target_q = torch.softmax(-d2.transpose(1, 2) / (2 * sigma**2), dim=-1)  # over the target points
    ce_q = -(target_q * torch.log_softmax(logits.transpose(1, 2), dim=-1)).sum(-1)  # (B, Nq)
    mt, mq = y_t > 0.5, y_q > 0.5
    n = mt.sum() + mq.sum()
    if n == 0:
        return logits.sum() * 0.0
    return (ce_t[mt].sum() + ce_q[mq].sum()) / n


@torch.no_grad()
def feature_partners(f_q: torch.Tensor, f_t: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """For each target point the query point with the most similar feature (cosine): (B, Nt, 3) from
    f_q (B, Nq, F), f_t (B, Nt, F), q (B, Nq, 3)."""
    sim = F.normalize(f_t.float(), dim=-1) @ F.normalize(f_q.float(), dim=-1).transpose(1, 2)
    return torch.gather(q.float(), 1, sim.argmax(-1)[..., None].expand(-1, -1, 3))


@torch.no_grad()
def match_recall(o_q: torch.Tensor, o_t: torch.Tensor, q: torch.Tensor, t_r: torch.Tensor, y_t: torch.Tensor,
                 tau: float = 0.1) -> float:
    """Share of the overlapping target points whose most similar query feature (cosine) lies within ``tau``
    diameters of the point's true position t_r: how much correspondence the features carry (shapes as in
    :func:`correspondence_loss`)."""
    ok = (feature_partners(o_q, o_t, q) - t_r.float()).norm(dim=-1) < tau
    m = y_t > 0.5
    return float(ok[m].float().mean()) if m.any() else 0.0


@torch.no_grad()
def overlap_f1(logits: torch.Tensor, labels: torch.Tensor, threshold: float = 0.0) -> dict[str, float]:
    """Precision, recall, F1 (and accuracy) of ``logits > threshold`` (0 = probability 0.5) vs labels.

    Precision is 0 when nothing is predicted positive, recall 0 when there is no positive label.
    """
    pred = logits.detach() > threshold
    y = labels.detach() > 0.5
    tp = (pred & y).sum().item()
    fp = (pred & ~y).sum().item()
    fn = (~pred & y).sum().item()
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1, "accuracy": (pred == y).float().mean().item()}


# --------------------------------------------------------------------------------------------------
# A synthetic toy task (tests, smoke runs)
# --------------------------------------------------------------------------------------------------


def _box_surface(lo: torch.Tensor, hi: torch.Tensor, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """n points uniformly on the surface of the axis-aligned box [lo, hi], with outward normals."""
    size = hi - lo
    areas = torch.stack([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat_interleave(2)
    face = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=g)
    u = torch.rand(n, 3, generator=g)
    p = lo + u * size
    axis = face // 2
    upper = (face % 2).bool()
    p[torch.arange(n), axis] = torch.where(upper, hi[axis], lo[axis])
    nrm = torch.zeros(n, 3)
    nrm[torch.arange(n), axis] = torch.where(upper, 1.0, -1.0)
    return p, nrm


def _random_rotation(g: torch.Generator, max_angle_deg: float = 180.0) -> torch.Tensor:
    """Uniform (Haar) rotation for max_angle >= 180 deg, else a random axis and an angle ~ U(0, max)."""
    if max_angle_deg >= 180.0:
        q = torch.randn(4, generator=g)
        q = q / q.norm()
    else:
        axis = torch.randn(3, generator=g)
        axis = axis / axis.norm()
        half = 0.5 * math.radians(max_angle_deg) * torch.rand(1, generator=g)
        q = torch.cat([torch.cos(half), torch.sin(half) * axis])
    w, x, y, z = q.tolist()
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _toy_object(g: torch.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense surface samples of a random asymmetric object: a box with a smaller box ("bump") on a face."""
    half = 0.2 + 0.3 * torch.rand(3, generator=g)
    bump = 0.06 + 0.1 * torch.rand(3, generator=g)
    axis = int(torch.randint(3, (1,), generator=g))
    sign = 1.0 if torch.rand(1, generator=g).item() < 0.5 else -1.0
    centre = (torch.rand(3, generator=g) * 2 - 1) * (half - bump).clamp(min=0)
    centre[axis] = sign * (half[axis] + bump[axis] * 0.999)
    boxes = [(-half, half), (centre - bump, centre + bump)]
    pts, nrms = [], []
    for i, (lo, hi) in enumerate(boxes):
        p, nr = _box_surface(lo, hi, n, g)
        olo, ohi = boxes[1 - i]
        inside = ((p > olo + 1e-6) & (p < ohi - 1e-6)).all(-1)
        pts.append(p[~inside])
        nrms.append(nr[~inside])
    return torch.cat(pts), torch.cat(nrms)


@torch.no_grad()
def make_toy_overlap_batch(
    batch: int,
    n: int,
    *,
    eps: float = 0.05,
    visible: tuple[float, float] = (0.3, 0.7),
    noise: float = 0.005,
    max_angle: float = 180.0,
    axis_cuts: bool = False,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Toy overlap task: Q = n points on a random asymmetric box-with-bump surface (normalised: centred,
    diameter 1), T = n points of a random half-space cut of it (visible fraction in ``visible``), noised
    (Gaussian, ``noise``), randomly rotated (uniformly on SO(3) for ``max_angle >= 180``, else by an angle up
    to ``max_angle`` degrees about a random axis) and re-centred on its own centroid; labels by
    :func:`overlap_labels` with ``eps``. The cut normal is uniform on the sphere, or with ``axis_cuts`` a
    random signed model axis jittered by 0.3 N(0, I) (an easier task: "which side is seen, how much").

    Returns (B, n, 3) ``q_xyz, q_nrm, t_xyz, t_nrm, t_r`` and (B, n) ``y_q, y_t``.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    out = {k: [] for k in ("q_xyz", "q_nrm", "t_xyz", "t_nrm", "t_r", "y_q", "y_t")}
    for _ in range(batch):
        pool, pool_n = _toy_object(g, 12 * n)
        centre = (pool.min(0).values + pool.max(0).values) / 2
        diam = torch.cdist(pool[::8], pool[::8]).max()
        pool = (pool - centre) / diam
        qi = torch.randperm(pool.shape[0], generator=g)[:n]
        q, qn = pool[qi], pool_n[qi]
        d = torch.randn(3, generator=g)
        if axis_cuts:  # cut normal = a random signed model axis, jittered
            k = int(torch.randint(6, (1,), generator=g))
            d = 0.3 * d
            d[k // 2] += 1.0 if k % 2 else -1.0
        d = d / d.norm()
        frac = visible[0] + (visible[1] - visible[0]) * torch.rand(1, generator=g).item()
        proj = pool @ d
        vis = torch.nonzero(proj >= torch.quantile(proj, 1.0 - frac)).squeeze(1)
        ti = vis[torch.randint(vis.numel(), (n,), generator=g)] if vis.numel() < n else vis[torch.randperm(vis.numel(), generator=g)[:n]]
        t_r = pool[ti] + noise * torch.randn(n, 3, generator=g)
        tn = pool_n[ti]
        rot = _random_rotation(g, max_angle)
        t_cam = t_r @ rot.T
        t_cam = t_cam - t_cam.mean(0)
        y_q, y_t = overlap_labels(q, t_r, eps)
        for k, v in zip(out, (q, qn, t_cam, tn @ rot.T, t_r, y_q, y_t)):
            out[k].append(v)
    return {k: torch.stack(v) for k, v in out.items()}
