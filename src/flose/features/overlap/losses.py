"""Phase-1 scoring of Phi's outputs against overlap labels: losses (BCE, correspondence InfoNCE), metrics.

The labels ``y_q``, ``y_t`` are inputs here. Training computes them in :func:`flose.samples.make_sample`
(against the dense clouds, eps = 1 % of the diameter); that function is the library's one definition of
the overlap labels.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F

__all__ = ["overlap_loss", "correspondence_loss", "feature_partners", "match_recall", "overlap_f1"]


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
    BCE alone); ``flose.config.FloseConfig``'s cpu preset adds it with weight 1 (``OverlapEncoderConfig.match_weight``).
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
