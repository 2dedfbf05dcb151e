"""The overlap-aware point encoder Phi (pipeline step 2), one module per concern.

* :mod:`~flose.features.overlap.config`: :class:`OverlapEncoderConfig` and its presets (``cpu``, ``paper``);
* :mod:`~flose.features.overlap.serialization`: space-filling-curve codes of voxel grids;
* :mod:`~flose.features.overlap.levels`: voxel keys, neighbour tables, patch layouts, :func:`build_levels`;
* :mod:`~flose.features.overlap.layers`: patch attention, voxel conv, PTv3 blocks, cross-cloud blocks, pooling;
* :mod:`~flose.features.overlap.encoder`: :class:`OverlapEncoder` (Phi);
* :mod:`~flose.features.overlap.losses`: phase-1 losses and metrics. The overlap labels they score against
  are computed by :func:`flose.samples.make_sample`.

This package re-exports the public names of its modules.
"""

from flose.features.overlap.config import OverlapEncoderConfig, preset
from flose.features.overlap.encoder import OverlapEncoder
from flose.features.overlap.layers import (
    MLP,
    Block,
    CrossCloudBlock,
    DropPath,
    GridPooling,
    GridUnpooling,
    SerializedAttention,
    VoxelConv,
    serialized_patch_attention,
)
from flose.features.overlap.levels import Level, PatchIndex, build_levels
from flose.features.overlap.losses import (
    correspondence_loss,
    feature_partners,
    match_recall,
    overlap_f1,
    overlap_loss,
)

__all__ = [
    "OverlapEncoderConfig",
    "OverlapEncoder",
    "preset",
    "overlap_loss",
    "correspondence_loss",
    "feature_partners",
    "match_recall",
    "overlap_f1",
    "serialized_patch_attention",
    "PatchIndex",
    "Level",
    "build_levels",
    "VoxelConv",
    "DropPath",
    "MLP",
    "SerializedAttention",
    "Block",
    "CrossCloudBlock",
    "GridPooling",
    "GridUnpooling",
]
