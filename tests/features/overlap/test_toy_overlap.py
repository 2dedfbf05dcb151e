"""Tests of the toy task's overlap labels (tests.helpers.toy_overlap)."""

from __future__ import annotations

import torch

from tests.helpers.toy_overlap import overlap_labels


def test_overlap_labels_hand_made():
    q = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1.0, 0], [0.0, 0.0, 1.0]])
    t_r = torch.tensor([[0.005, 0, 0], [5.0, 5, 5], [0.0, 1.0, 0.01]])  # last one exactly at eps
    y_q, y_t = overlap_labels(q, t_r, 0.01)
    assert y_q.tolist() == [1.0, 0.0, 1.0, 0.0] and y_t.tolist() == [1.0, 0.0, 1.0]
    assert y_q.dtype == torch.float32
    y_q2, y_t2 = overlap_labels(q, t_r, 0.01, method="kdtree")
    assert torch.equal(y_q, y_q2) and torch.equal(y_t, y_t2)
    # random clouds: chunked cdist == kd-tree, batched == unbatched
    gen = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 700, 3, generator=gen), torch.rand(2, 500, 3, generator=gen)
    yb_q, yb_t = overlap_labels(a, b, 0.05, chunk=128)
    for i in range(2):
        k_q, k_t = overlap_labels(a[i], b[i], 0.05, method="kdtree")
        assert torch.equal(yb_q[i], k_q) and torch.equal(yb_t[i], k_t)
    assert 0.1 < yb_q.mean() < 0.9
