"""Settings of the overlap encoder Phi: :class:`OverlapEncoderConfig` with its named presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Literal

from flose.features.overlap.serialization import MAX_DEPTH, ORDERS

__all__ = ["OverlapEncoderConfig", "preset"]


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
    cpe_zero_init: bool = True  # start the xCPE branch at zero (its LayerNorm gain = 0); see layers.Block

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
      (2.2 M parameters). The grid stays at 0.02 at every point count: ``flose.config.FloseConfig``'s cpu
      preset runs it at N = 128 with this grid (and ``match_weight = 1``).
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
