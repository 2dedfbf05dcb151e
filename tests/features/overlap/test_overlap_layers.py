"""Tests of the layers of Phi (flose.features.overlap.layers) against naive references."""

from __future__ import annotations

import itertools

import pytest
import torch
import torch.nn.functional as F

from flose.features.overlap.config import preset
from flose.features.overlap.layers import CrossCloudBlock, GridPooling, VoxelConv, serialized_patch_attention
from flose.features.overlap.levels import _group_index, build_levels
from tests.helpers.toy_overlap import flat_clouds


def test_grid_pooling_takes_the_max_per_voxel():
    cfg = preset("cpu").replace(norm="ln")
    xyz = torch.tensor([[0.0, 0, 0], [0.01, 0.01, 0.01], [0.5, 0.5, 0.5]])  # first two share a stride-2 voxel
    levels = build_levels(xyz, torch.zeros(3, 3), torch.zeros(3, dtype=torch.long), 1, cfg)
    pool = GridPooling(2, 2, cfg)
    with torch.no_grad():
        pool.proj.weight.copy_(torch.eye(2))
        pool.proj.bias.zero_()
    pool.norm = torch.nn.Identity()
    pool.act = torch.nn.Identity()
    x = torch.tensor([[1.0, 5.0], [3.0, -1.0], [7.0, 7.0]])
    out = pool(x, levels[0], levels[1])
    assert levels[1].num_points == 2
    assert torch.equal(out, torch.tensor([[3.0, 5.0], [7.0, 7.0]]))


def test_voxel_conv_matches_a_naive_reference(toy2):
    cfg = preset("cpu")
    xyz, nrm, cloud, nc = flat_clouds(toy2)
    lv = build_levels(xyz, nrm, cloud, nc, cfg)[1]
    torch.manual_seed(0)
    conv = VoxelConv(4, 5, 3)
    x = torch.randn(lv.num_points, 4)
    out = conv(x, lv)
    table = {(int(c), *map(int, g)): i for i, (c, g) in enumerate(zip(lv.cloud, lv.grid))}
    offs = list(itertools.product((-1, 0, 1), repeat=3))
    ref = torch.zeros_like(out)
    for i in range(0, lv.num_points, 7):
        c, g = int(lv.cloud[i]), lv.grid[i].tolist()
        acc = conv.bias.clone()
        for t, (dx, dy, dz) in enumerate(offs):
            j = table.get((c, g[0] + dx, g[1] + dy, g[2] + dz))
            if j is not None:
                acc = acc + x[j] @ conv.weight[t]
        ref[i] = acc
    sel = torch.arange(0, lv.num_points, 7)
    assert torch.allclose(out[sel], ref[sel], atol=1e-5)
    # level 0 with two points in one voxel: the conv reads the voxel mean and broadcasts its output
    xyz = torch.tensor([[0.0, 0, 0], [0.001, 0, 0], [0.03, 0, 0]])  # voxels (0,0,0) x2 and (1,0,0)
    lv0 = build_levels(xyz, torch.zeros(3, 3), torch.zeros(3, dtype=torch.long), 1, cfg)[0]
    assert lv0.num_voxels == 2
    x = torch.randn(3, 4)
    out = conv(x, lv0)
    centre, left = offs.index((0, 0, 0)), offs.index((-1, 0, 0))
    assert torch.allclose(out[0], out[1])
    assert torch.allclose(out[2], conv.bias + x[2] @ conv.weight[centre] + x[:2].mean(0) @ conv.weight[left], atol=1e-6)
    stem = VoxelConv(4, 5, 3, self_term=True)
    y = stem(x, lv0)
    assert not torch.allclose(y[0], y[1])  # the per-point term keeps co-voxel points apart


def _naive_group_attention(qkv, groups, heads):
    c = qkv.shape[1] // 3
    out = torch.empty(qkv.shape[0], c)
    for idx in groups:
        q, k, v = qkv[idx].view(len(idx), 3, heads, c // heads).permute(1, 2, 0, 3)
        out[idx] = F.scaled_dot_product_attention(q, k, v).transpose(0, 1).reshape(len(idx), c)
    return out


def test_patch_attention_padding_does_not_leak():
    gen = torch.Generator().manual_seed(0)
    counts = torch.tensor([70, 5, 64, 129])  # partial, tiny, exact, partial patches with K = 32
    cloud = torch.repeat_interleave(torch.arange(4), counts)
    m = cloud.numel()
    perm = torch.randperm(m, generator=gen)  # an arbitrary serialisation order...
    perm = perm[torch.argsort(cloud[perm], stable=True)]  # ...grouped by cloud
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(m) - starts[cloud[perm]]
    index = _group_index(cloud[perm], rank, perm, counts, 32)
    assert index.valid is not None and index.num_full < index.num_groups
    qkv = torch.randn(m, 3 * 16, generator=gen)
    ref = serialized_patch_attention(qkv, index, 4)
    for fill in (1e4, -3.0, torch.randn(48, generator=gen) * 100):  # (finite: 0 * NaN is NaN)
        alt = serialized_patch_attention(qkv, index, 4, pad_fill=fill)
        assert torch.allclose(ref, alt, atol=1e-6), fill
    # equals attention over the real points of each patch of 32 consecutive (serialised) points
    groups = []
    for c in range(4):
        seq = perm[cloud[perm] == c]
        groups += [seq[i : i + 32] for i in range(0, len(seq), 32)]
    assert torch.allclose(ref, _naive_group_attention(qkv, groups, 4), atol=1e-5)


@pytest.mark.parametrize("mode", ["cross", "joint"])
def test_cross_cloud_block_matches_per_sample_attention(mode, toy2):
    cfg = preset("cpu").replace(cross_mode=mode)
    q = toy2["q_xyz"][:, :100]  # Q and T of different sizes
    batch = dict(toy2, q_xyz=q, q_nrm=toy2["q_nrm"][:, :100])
    b, nq, nt = 2, 100, toy2["t_xyz"].shape[1]
    xyz = torch.cat([batch["q_xyz"], batch["t_xyz"]], 1).reshape(-1, 3)
    nrm = torch.cat([batch["q_nrm"], batch["t_nrm"]], 1).reshape(-1, 3)
    cloud = (2 * torch.arange(b)[:, None] + (torch.arange(nq + nt) >= nq)[None]).reshape(-1)
    lv = build_levels(xyz, nrm, cloud, 2 * b, cfg)[1]
    torch.manual_seed(0)
    blk = CrossCloudBlock(16, 2, cfg).eval()
    x = torch.randn(lv.num_points, 16)
    out = blk(x, lv)
    qkv = blk.qkv(blk.norm1(x) + blk.side_embed[lv.side])
    att = torch.empty_like(x)
    for smp in range(b):
        idx = torch.nonzero(lv.cloud // 2 == smp).squeeze(1)
        qq, kk, vv = qkv[idx].view(len(idx), 3, 2, 8).permute(1, 2, 0, 3)
        side = lv.side[idx]
        mask = (side[:, None] != side[None, :]) if mode == "cross" else None
        att[idx] = F.scaled_dot_product_attention(qq, kk, vv, attn_mask=mask).transpose(0, 1).reshape(len(idx), 16)
    ref = x + blk.proj(att)
    ref = ref + blk.mlp(blk.norm2(ref))
    assert torch.allclose(out, ref, atol=1e-5)
