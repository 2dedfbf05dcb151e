"""Index structures of one batch at every resolution level of Phi, built once per forward without gradients.

A batch is one flat point list with cloud ids (``2 b`` = Q of sample b, ``2 b + 1`` = T of sample b).
:func:`build_levels` quantises each cloud on a grid of ``grid_size`` (normalised units) whose origin is
the cloud's own minimum corner, and pools by the configured strides; the code depth is fixed by the
config, not fitted to the batch, so a sample's levels never depend on the other samples of the batch.
Each :class:`Level` holds, for its points:

* voxel keys ``(cloud, x, y, z)`` packed into int64 and sorted once, from which the submanifold
  neighbour tables of :class:`flose.features.overlap.layers.VoxelConv` come by ``searchsorted``;
* one permutation per space-filling curve (z, z-trans, Hilbert, Hilbert-trans;
  :mod:`flose.features.overlap.serialization`, cloud index in the high bits of the code), so sorting by a
  code groups the points cloud by cloud. Ties in the level-0 codes (several points in one voxel) are
  broken by the exact coordinates and normals, never by input position: the encoder is
  permutation-equivariant. In training the order list of each level is randomly permuted (PTv3's order
  shuffling);
* the padded patch layouts (:class:`PatchIndex`) of serialised patch attention and of the per-sample
  joint Q+T attention, and the point -> parent map of grid pooling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from flose.features.overlap.config import OverlapEncoderConfig
from flose.features.overlap.serialization import encode

__all__ = ["PatchIndex", "Level", "build_levels"]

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
