"""The overlap-aware point encoder Phi of the paper (pipeline step 2), a PTv3-style U-Net over both clouds of a sample.

Input: one *sample* = two point clouds with unit normals, ``Q`` (N points on the object model surface,
model frame) and ``T`` (points lifted from the depth image, camera frame), both normalised (centred and
divided by the object diameter) but in *different, unaligned* frames. Output: per-point hidden features
``O`` (F = 64) for both clouds and, from the RPF overlap head ``LayerNorm(64) -> Linear(64, 16) -> ReLU
-> Linear(16, 1)``, one logit per point: "this point of Q has a point of T^r within eps" (and vice versa),
trained with BCE (phase 1, :mod:`flose.features.overlap.losses`). At inference the head is dropped:
:meth:`OverlapEncoder.features`.

Architecture (faithful in spirit to PTv3 / the RPF ``PointTransformerV3Objcentric`` encoder): a stem
(5x5x5 voxel conv + per-point term), encoder stages of PTv3 blocks separated by grid pooling, decoder
stages that unpool back to the finest level with skip connections, and cross-cloud (Q<->T) blocks after
the stages listed in ``cross_stages`` / ``dec_cross_stages``. The index structures are built per forward
by :func:`flose.features.overlap.levels.build_levels`; the layers are in
:mod:`flose.features.overlap.layers`.

Conventions: batched API ``forward(q_xyz (B, Nq, 3), q_nrm, t_xyz (B, Nt, 3), t_nrm)``; internally the
batch is one flat point list with cloud ids ``2 b`` (Q of sample b) and ``2 b + 1`` (T of sample b).
Outputs are float32 whatever the autocast dtype. Randomness (order shuffling, drop path) only in training
mode and from the global torch RNG, so eval mode is deterministic.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from flose.features.overlap.config import OverlapEncoderConfig, preset
from flose.features.overlap.layers import Block, CrossCloudBlock, GridPooling, GridUnpooling, VoxelConv, _norm
from flose.features.overlap.levels import build_levels

__all__ = ["OverlapEncoder"]


class _Stage(nn.Module):
    def __init__(self, blocks: list[nn.Module], cross: list[nn.Module], sample: nn.Module | None):
        super().__init__()
        self.sample = sample  # GridPooling (encoder) or GridUnpooling (decoder), or None
        self.blocks = nn.ModuleList(blocks)
        self.cross = nn.ModuleList(cross)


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
