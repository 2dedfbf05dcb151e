"""Tests of the per-level index structures (flose.features.overlap.levels) with pooling / unpooling."""

from __future__ import annotations

import torch

from flose.features.overlap.config import preset
from flose.features.overlap.layers import GridPooling, GridUnpooling
from flose.features.overlap.levels import build_levels
from tests.helpers.toy_overlap import flat_clouds


def test_levels_pooling_and_unpooling_restore_order(toy2):
    cfg = preset("cpu")
    xyz, nrm, cloud, nc = flat_clouds(toy2)
    levels = build_levels(xyz, nrm, cloud, nc, cfg)
    assert len(levels) == cfg.num_stages
    assert levels[0].num_points == xyz.shape[0]
    for fine, coarse, stride in zip(levels[:-1], levels[1:], cfg.stride):
        inv = fine.pool_inv
        assert inv.shape == (fine.num_points,) and coarse.num_points < fine.num_points
        assert torch.equal(torch.unique(inv), torch.arange(coarse.num_points))  # every voxel has children
        assert torch.equal(coarse.grid[inv], torch.div(fine.grid, stride, rounding_mode="floor"))
        assert torch.equal(coarse.cloud[inv], fine.cloud)  # pooling never mixes clouds
        assert torch.equal(coarse.counts.sum(), torch.tensor(coarse.num_points))
        for perm in coarse.orders:  # each order is a permutation, grouped by cloud
            assert torch.equal(torch.sort(perm).values, torch.arange(coarse.num_points))
            assert bool((coarse.cloud[perm][1:] >= coarse.cloud[perm][:-1]).all())
    # unpooling twice maps every original point back to its own level-2 voxel, in the input order
    parent = levels[1].pool_inv[levels[0].pool_inv]
    grid2 = levels[2].grid.float()
    back = grid2.index_select(0, levels[1].pool_inv).index_select(0, levels[0].pool_inv)
    assert torch.equal(back, torch.div(levels[0].grid, 4, rounding_mode="floor").float())
    assert torch.equal(levels[2].grid[parent], levels[0].grid // 4)

    # modules: shapes, and unpooling output in the fine level's (input) point order
    c0, c1 = 8, 16
    pool = GridPooling(c0, c1, cfg).eval()
    unpool = GridUnpooling(c1, c0, c0, cfg).eval()
    x0 = torch.randn(levels[0].num_points, c0)
    x1 = pool(x0, levels[0], levels[1])
    assert x1.shape == (levels[1].num_points, c1)
    y0 = unpool(x1, x0, levels[0])
    assert y0.shape == x0.shape
    # the coarse contribution is constant within each parent voxel
    coarse_part = unpool.proj(x1)[levels[0].pool_inv]
    assert torch.allclose(y0 - unpool.proj_skip(x0), coarse_part, atol=1e-6)
