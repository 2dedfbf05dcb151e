"""Tests of the space-filling-curve codes (flose.features.overlap.serialization)."""

from __future__ import annotations

import pytest
import torch

from flose.features.overlap import serialization as ser


def _cube(depth: int) -> torch.Tensor:
    r = torch.arange(1 << depth)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


@pytest.mark.parametrize("order", ser.ORDERS)
def test_codes_are_a_bijection_of_the_grid(order):
    depth = 4
    g = _cube(depth)
    code = ser.encode(g, None, depth, order)
    assert code.dtype == torch.int64
    assert torch.equal(torch.sort(code).values, torch.arange(8**depth))  # onto [0, 8^d), no collision
    back, _ = ser.decode(code, depth, order)
    assert torch.equal(back, g)
    # full 16-bit depth, random cells, with cloud ids in the high bits
    gen = torch.Generator().manual_seed(0)
    g = torch.randint(0, 1 << 16, (5000, 3), generator=gen)
    cloud = torch.randint(0, 100, (5000,), generator=gen)
    code = ser.encode(g, cloud, 16, order)
    back, c = ser.decode(code, 16, order)
    assert torch.equal(back, g) and torch.equal(c, cloud)
    assert bool((code >= 0).all())


@pytest.mark.parametrize("order", ["hilbert", "hilbert-trans"])
def test_hilbert_consecutive_cells_are_face_neighbours(order):
    g = _cube(3)
    s = g[torch.argsort(ser.encode(g, None, 3, order))]
    assert bool(((s[1:] - s[:-1]).abs().sum(1) == 1).all())


def test_z_order_matches_bit_interleaving_by_hand():
    # x = 0b11, y = 0b01, z = 0b10 -> triples (x1 y1 z1)(x0 y0 z0) = (1 0 1)(1 1 0) = 0b101110
    assert ser.z_order_encode(torch.tensor([[3, 1, 2]]), 2).item() == 0b101110
    # transposed variants swap x and y
    assert ser.encode(torch.tensor([[3, 1, 2]]), None, 2, "z-trans").item() == 0b011110


def test_nearby_points_have_nearby_codes():
    """Mean rank distance along the curve between each cell and its nearest neighbour."""
    gen = torch.Generator().manual_seed(0)
    depth = 6
    cells = torch.unique(torch.randint(0, 1 << depth, (3000, 3), generator=gen), dim=0)
    d = torch.cdist(cells.float(), cells.float())
    d.fill_diagonal_(float("inf"))
    nn_idx = d.argmin(1)

    def mean_rank_gap(perm):
        rank = torch.empty_like(perm)
        rank[perm] = torch.arange(perm.numel())
        return (rank - rank[nn_idx]).abs().float().mean().item()

    rand = mean_rank_gap(torch.randperm(cells.shape[0], generator=gen))
    gaps = {o: mean_rank_gap(torch.argsort(ser.encode(cells, None, depth, o))) for o in ser.ORDERS}
    assert all(g < 0.2 * rand for g in gaps.values()), (gaps, rand)
    # consecutive points along the curve are close in space: Hilbert better than z better than random
    def mean_step(perm):
        s = cells[perm].float()
        return (s[1:] - s[:-1]).norm(dim=1).mean().item()

    steps = {o: mean_step(torch.argsort(ser.encode(cells, None, depth, o))) for o in ("z", "hilbert")}
    assert steps["hilbert"] < steps["z"] < 0.5 * mean_step(torch.randperm(cells.shape[0], generator=gen))
