"""The learned part of Flose: overlap encoder Phi + (frozen, precomputed) appearance features + flow model Psi.

Batches are dicts of float32 tensors (see :func:`collate`): ``q, q_nrm, t, t_nrm`` (B, N, 3) normalised
clouds; ``feat_q, feat_t`` (B, N, F) PCA-projected appearance features; for training ``t_r`` (B, N, 3)
and ``y_q, y_t`` (B, N) overlap labels. Rows of the flow's point set are ``[Q | T]`` (Q = anchor).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from flose.config import FloseConfig
from flose.samples import PointSample
from flose.features.overlap.encoder import OverlapEncoder
from flose.features.overlap.losses import correspondence_loss, overlap_loss
from flose.flow.cfm import cfm_loss, euler_sample, loss_weight, noise_like, sample_time
from flose.flow.dit import FlowCondition, FlowDiT
from flose.flow.encoding import fuse_features


def collate(samples: list[PointSample], feat_dim: int, device: torch.device | str = "cpu") -> dict:
    """Stack PointSamples into a batch dict of tensors (labels and T^r only when every sample has them)."""
    def st(name, dtype=torch.float32):
        return torch.as_tensor(np.stack([getattr(s, name) for s in samples]), dtype=dtype, device=device)

    b = {k: st(k) for k in ("q", "q_nrm", "t", "t_nrm")}
    N = b["q"].shape[1]
    for k, side in (("feat_q", "q"), ("feat_t", "t")):
        if all(getattr(s, k) is not None for s in samples):
            b[k] = st(k)
        else:
            b[k] = torch.zeros(len(samples), N, feat_dim, device=device)
    if all(s.t_r is not None for s in samples):
        b["t_r"] = st("t_r")
        b["y_q"] = st("y_q")
        b["y_t"] = st("y_t")
    return b


class FloseModel(nn.Module):
    """Phi (``self.encoder``) and Psi (``self.flow``). Appearance features arrive precomputed in the batch."""

    def __init__(self, cfg: FloseConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = OverlapEncoder(cfg.encoder)
        self.flow = FlowDiT(cfg.flow)
        if self.encoder.feature_dim != cfg.flow.feat_dim:
            raise ValueError(f"encoder F={self.encoder.feature_dim} != flow feat_dim={cfg.flow.feat_dim}")

    # ---- phase 1
    def overlap_loss(self, batch: dict) -> tuple[torch.Tensor, dict]:
        out = self.encoder(batch["q"], batch["q_nrm"], batch["t"], batch["t_nrm"])
        logits = torch.cat([out["logit_q"], out["logit_t"]], 1)
        labels = torch.cat([batch["y_q"], batch["y_t"]], 1)
        bce = overlap_loss(logits.float(), labels)
        parts = {"loss_bce": float(bce.detach())}
        loss = bce
        ec = self.cfg.encoder
        if ec.match_weight > 0:
            match = correspondence_loss(out["o_q"], out["o_t"], batch["q"], batch["t_r"], batch["y_q"], batch["y_t"],
                                        sigma=ec.match_sigma, temperature=ec.match_temperature)
            loss = bce + ec.match_weight * match
            parts["loss_match"] = float(match.detach())
        return loss, {"loss": float(loss.detach()), **parts, "logits": logits.detach(), "labels": labels,
                      "o_q": out["o_q"].detach(), "o_t": out["o_t"].detach()}

    # ---- conditioning
    def features(self, batch: dict, grad: bool = False) -> torch.Tensor:
        """F = norm(norm(O) + norm(S)) for all 2N points (B, 2N, F); switches from the config."""
        O = None
        if self.cfg.use_overlap:
            with torch.set_grad_enabled(grad):
                o_q, o_t = self.encoder.features(batch["q"], batch["q_nrm"], batch["t"], batch["t_nrm"])
            O = torch.cat([o_q, o_t], 1).float()
        S = torch.cat([batch["feat_q"], batch["feat_t"]], 1) if self.cfg.use_appearance else None
        if O is None and S is None:
            return torch.zeros(batch["q"].shape[0], 2 * batch["q"].shape[1], self.cfg.feat_dim, device=batch["q"].device)
        return fuse_features(O, S, use_overlap=O is not None, use_appearance=S is not None)

    def condition(self, batch: dict, grad: bool = False) -> FlowCondition:
        F = self.features(batch, grad=grad)
        coords = torch.cat([batch["q"], batch["t"]], 1)
        normals = torch.cat([batch["q_nrm"], batch["t_nrm"]], 1)
        return self.flow.prepare(F, coords, normals, batch["q"].shape[1])

    # ---- phase 2
    def flow_loss(self, batch: dict, generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        cond = self.condition(batch, grad=False)  # the encoder is frozen in phase 2
        x0 = torch.cat([batch["q"], batch["t_r"]], 1)
        B = x0.shape[0]
        # per-sample t and noise drawn by the data pipeline make the loss independent of how a global
        # batch is split over devices (DDP) and micro-batches
        t = batch["flow_t"] if "flow_t" in batch else sample_time(B, generator, device=x0.device)
        noise = batch["noise"] if "noise" in batch else noise_like(x0, generator)
        fc = self.cfg.flow
        # velocity (the paper): the anchor's null field is part of the loss (RPF); edm: only the T rows
        # are supervised (the sampler resets Q anyway) and each sample is weighted to unit difficulty
        loss, parts = cfm_loss(self.flow.velocity_fn(cond), x0, batch["q"].shape[1], t, noise,
                               anchor_in_loss=fc.param == "velocity",
                               weight=None if fc.param == "velocity" else loss_weight(t, fc.param, fc.sigma_data))
        return loss, {k: float(v) for k, v in parts.items()}

    @torch.no_grad()
    def sample(self, batch: dict, steps: int, generator: torch.Generator | None = None,
               cond: FlowCondition | None = None, chunk: int | None = None) -> torch.Tensor:
        """K-step Euler from noise (t=1) to data (t=0): T_hat (B, N, 3) in the normalised query frame.

        chunk: samples per forward pass (None: all at once). The noise is drawn for the whole batch first, so
        the result does not depend on it; on a CPU smaller passes stay in the caches (docs/speed.md#flow)."""
        cond = cond if cond is not None else self.condition(batch)
        q = batch["q"]
        # the noise is drawn where the generator lives (CPU by default) and moved to the model's device, so the same
        # seed gives the same noise on every device
        gdev = generator.device if generator is not None else q.device
        x1 = torch.randn(q.shape[0], 2 * q.shape[1], 3, generator=generator, device=gdev).to(q.device)
        B = q.shape[0]
        step = B if not chunk or chunk >= B else int(chunk)
        parts = [euler_sample(self.flow.velocity_fn(FlowCondition(cond.h0[i:i + step], cond.n_query), target_only=True),
                              x1[i:i + step], q[i:i + step], steps) for i in range(0, B, step)]
        return parts[0] if len(parts) == 1 else torch.cat(parts, 0)
