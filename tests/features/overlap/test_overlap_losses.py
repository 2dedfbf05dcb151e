"""Tests of the phase-1 losses and metrics (flose.features.overlap.losses)."""

from __future__ import annotations

import math

import torch

from flose.features.overlap.losses import correspondence_loss, match_recall, overlap_f1, overlap_loss


def test_overlap_loss_and_f1():
    logits = torch.zeros(4)
    labels = torch.tensor([1.0, 0.0, 0.0, 0.0])
    assert math.isclose(overlap_loss(logits, labels).item(), math.log(2), rel_tol=1e-6)
    # balanced: the positive weighs #neg/#pos = 3
    assert math.isclose(overlap_loss(logits, labels, pos_weight="balanced").item(), 6 * math.log(2) / 4, rel_tol=1e-6)
    assert math.isclose(overlap_loss(logits, labels, pos_weight=2.0).item(), 5 * math.log(2) / 4, rel_tol=1e-6)
    mask = torch.tensor([True, True, False, False])
    assert math.isclose(overlap_loss(logits, labels, mask=mask).item(), math.log(2), rel_tol=1e-6)
    m = overlap_f1(torch.tensor([2.0, 1.0, -1.0, -3.0, 0.5]), torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0]))
    assert math.isclose(m["precision"], 2 / 3) and math.isclose(m["recall"], 2 / 3) and math.isclose(m["f1"], 2 / 3)
    assert overlap_f1(-torch.ones(3), torch.ones(3))["f1"] == 0.0


def _corr_toy(b=2, n=48, seed=0):
    """Q random in the unit cube; T = a permuted copy of Q's first 32 points (overlap) and 16 far-away points."""
    g = torch.Generator().manual_seed(seed)
    q = torch.rand(b, n, 3, generator=g)
    perm = torch.stack([torch.randperm(32, generator=g) for _ in range(b)])
    t_r = torch.cat([torch.gather(q[:, :32], 1, perm[..., None].expand(-1, -1, 3)), torch.rand(b, n - 32, 3, generator=g) + 5], 1)
    y_t = torch.cat([torch.ones(b, 32), torch.zeros(b, n - 32)], 1)
    y_q = torch.cat([torch.ones(b, 32), torch.zeros(b, n - 32)], 1)
    return q, t_r, y_q, y_t, perm


def test_correspondence_loss_rewards_matching_features_and_ignores_points_without_overlap():
    q, t_r, y_q, y_t, perm = _corr_toy()
    b, n = q.shape[:2]
    f_q = torch.eye(n).expand(b, n, n).clone()  # one-hot of the query index
    f_t = torch.zeros(b, n, n)
    f_t[:, :32] = torch.gather(f_q[:, :32], 1, perm[..., None].expand(-1, -1, n))  # each T point: its partner's feature
    f_t[:, 32:] = torch.randn(b, n - 32, n, generator=torch.Generator().manual_seed(1))
    kw = dict(sigma=0.01, temperature=0.05)
    good = correspondence_loss(f_q, f_t, q, t_r, y_q, y_t, **kw)
    shuffled = correspondence_loss(f_q, f_t[:, torch.randperm(n)], q, t_r, y_q, y_t, **kw)
    assert good < 0.05 < shuffled  # near the minimum (one-hot targets, sharp softmax) vs far from it
    assert match_recall(f_q, f_t, q, t_r, y_t, tau=0.01) == 1.0
    assert match_recall(f_q, torch.roll(f_t, 1, dims=1), q, t_r, y_t, tau=0.01) < 0.2
    # points without overlap add no term of their own (they only compete as negatives): counting them
    # would charge the loss for partners they do not have
    assert correspondence_loss(f_q, f_t, q, t_r, torch.ones_like(y_q), torch.ones_like(y_t), **kw) > 10 * good
    # no overlap at all: zero, and still differentiable
    f = f_q.clone().requires_grad_()
    z = correspondence_loss(f, f_t, q, t_r, torch.zeros_like(y_q), torch.zeros_like(y_t))
    z.backward()
    assert z.item() == 0.0 and f.grad is not None


def test_correspondence_loss_trains_free_features_to_match():
    q, t_r, y_q, y_t, _ = _corr_toy(seed=3)
    g = torch.Generator().manual_seed(0)
    f_q = torch.randn(*q.shape[:2], 16, generator=g).requires_grad_()
    f_t = torch.randn(*q.shape[:2], 16, generator=g).requires_grad_()
    before = match_recall(f_q, f_t, q, t_r, y_t, tau=0.01)
    opt = torch.optim.Adam([f_q, f_t], lr=0.05)
    for _ in range(200):
        opt.zero_grad()
        correspondence_loss(f_q, f_t, q, t_r, y_q, y_t, sigma=0.01, temperature=0.1).backward()
        opt.step()
    assert before < 0.2 and match_recall(f_q, f_t, q, t_r, y_t, tau=0.01) > 0.9
