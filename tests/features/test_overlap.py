"""Tests of the overlap-aware encoder Phi (flose.features.overlap) and its serialisation."""

from __future__ import annotations

import itertools
import math
import time

import pytest
import torch
import torch.nn.functional as F

from flose.features import serialization as ser
from flose.features.overlap import (
    CrossCloudBlock,
    GridPooling,
    GridUnpooling,
    OverlapEncoder,
    OverlapEncoderConfig,
    VoxelConv,
    _group_index,
    build_levels,
    correspondence_loss,
    count_parameters,
    make_toy_overlap_batch,
    match_recall,
    overlap_f1,
    overlap_labels,
    overlap_loss,
    preset,
    serialized_patch_attention,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These tests run many small ops: one thread is faster and far more stable on a shared 2-core box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _cube(depth: int) -> torch.Tensor:
    r = torch.arange(1 << depth)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def _flat(batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    b, n = batch["q_xyz"].shape[:2]
    xyz = torch.cat([batch["q_xyz"], batch["t_xyz"]], 1).reshape(-1, 3)
    nrm = torch.cat([batch["q_nrm"], batch["t_nrm"]], 1).reshape(-1, 3)
    cloud = (2 * torch.arange(b)[:, None] + (torch.arange(2 * n) >= n)[None]).reshape(-1)
    return xyz, nrm, cloud, 2 * b


def _args(batch: dict):
    return batch["q_xyz"], batch["q_nrm"], batch["t_xyz"], batch["t_nrm"]


# ------------------------------------------------------------------------------------------------
# Serialisation
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# Levels, pooling, unpooling, voxel conv, patch attention
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def toy2():
    return make_toy_overlap_batch(2, 160, generator=torch.Generator().manual_seed(3))


def test_levels_pooling_and_unpooling_restore_order(toy2):
    cfg = preset("cpu")
    xyz, nrm, cloud, nc = _flat(toy2)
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
    xyz, nrm, cloud, nc = _flat(toy2)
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


# ------------------------------------------------------------------------------------------------
# The encoder
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cpu_model():
    torch.manual_seed(0)
    return OverlapEncoder("cpu").eval()


def test_output_shapes_dtypes_and_features(cpu_model, toy2):
    out = cpu_model(*_args(toy2))
    b, n = toy2["q_xyz"].shape[:2]
    f = cpu_model.feature_dim
    assert f == 64
    assert out["o_q"].shape == (b, n, f) and out["o_t"].shape == (b, n, f)
    assert out["logit_q"].shape == (b, n) and out["logit_t"].shape == (b, n)
    assert all(v.dtype == torch.float32 and bool(torch.isfinite(v).all()) for v in out.values())
    o_q, o_t = cpu_model.features(*_args(toy2))
    assert torch.equal(o_q, out["o_q"]) and torch.equal(o_t, out["o_t"])  # deterministic in eval mode
    # Q and T of different sizes
    out2 = cpu_model(toy2["q_xyz"][:, :100], toy2["q_nrm"][:, :100], toy2["t_xyz"], toy2["t_nrm"])
    assert out2["logit_q"].shape == (b, 100) and out2["o_t"].shape == (b, n, f)


def test_autocast_bf16_cpu(cpu_model, toy2):
    # bf16 matmuls are emulated (slow) on CPUs without AVX512-BF16/AMX: keep this input tiny
    args = [a[:1, :48] for a in _args(toy2)]
    ref = cpu_model(*args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cpu_model(*args)
    for k in ref:
        assert out[k].dtype == torch.float32 and bool(torch.isfinite(out[k]).all())
        rel = (out[k] - ref[k]).norm() / ref[k].norm()
        assert rel < 0.1, (k, rel)


def test_permuting_inputs_permutes_outputs(cpu_model, toy2):
    q, qn, t, tn = (a.clone() for a in _args(toy2))
    # add near-duplicate points so that several points share level-0 voxels (ties in the codes)
    q[:, 1::7] = q[:, ::7][:, : q[:, 1::7].shape[1]] + 1e-4
    qn[:, 1::7] = qn[:, ::7][:, : qn[:, 1::7].shape[1]]
    gen = torch.Generator().manual_seed(1)
    pq = torch.stack([torch.randperm(q.shape[1], generator=gen) for _ in range(q.shape[0])])
    pt = torch.stack([torch.randperm(t.shape[1], generator=gen) for _ in range(t.shape[0])])
    take = lambda a, p: torch.gather(a, 1, p[..., None].expand(-1, -1, a.shape[-1]))
    xyz, nrm, cloud, nc = _flat(dict(q_xyz=q, q_nrm=qn, t_xyz=t, t_nrm=tn))
    lv0 = build_levels(xyz, nrm, cloud, nc, cpu_model.cfg)[0]
    assert lv0.num_voxels < lv0.num_points  # ties in the level-0 codes do occur
    ref = cpu_model(q, qn, t, tn)
    out = cpu_model(take(q, pq), take(qn, pq), take(t, pt), take(tn, pt))
    assert torch.allclose(out["o_q"], take(ref["o_q"], pq), atol=1e-4, rtol=1e-4)
    assert torch.allclose(out["o_t"], take(ref["o_t"], pt), atol=1e-4, rtol=1e-4)
    assert torch.allclose(out["logit_q"], torch.gather(ref["logit_q"], 1, pq), atol=1e-4, rtol=1e-4)


def test_samples_are_independent_and_q_sees_t(cpu_model, toy2):
    args = list(_args(toy2))
    ref = cpu_model(*args)
    # changing sample 1 leaves sample 0 untouched (per-cloud grids, fixed code depth, eval-mode norms)
    other = [a.clone() for a in args]
    other[2][1] = other[2][1].flip(0) * 0.7
    other[0][1] = other[0][1] * 0.9
    out = cpu_model(*other)
    assert torch.allclose(out["o_q"][0], ref["o_q"][0], atol=1e-5)
    assert torch.allclose(out["o_t"][0], ref["o_t"][0], atol=1e-5)
    # ...and Q's features depend on T (the cross-cloud exchange)
    other = [a.clone() for a in args]
    other[2][0] = other[2][0][:, [1, 2, 0]]
    other[3][0] = other[3][0][:, [1, 2, 0]]
    out = cpu_model(*other)
    assert (out["o_q"][0] - ref["o_q"][0]).abs().max() > 1e-3


def test_training_mode_shuffles_orders_reproducibly(toy2):
    cfg = preset("cpu")
    xyz, nrm, cloud, nc = _flat(toy2)
    fixed = build_levels(xyz, nrm, cloud, nc, cfg)
    torch.manual_seed(5)
    a = build_levels(xyz, nrm, cloud, nc, cfg, shuffle=True)
    torch.manual_seed(5)
    b = build_levels(xyz, nrm, cloud, nc, cfg, shuffle=True)
    key = lambda lv: [tuple(o.tolist()) for o in lv.orders]
    assert [key(x) for x in a] == [key(x) for x in b]
    assert sorted(key(a[0])) == sorted(key(fixed[0]))  # same orders, permuted
    # the 4 orders are different permutations
    assert len(set(key(fixed[0]))) == len(cfg.orders)
    # a training step runs, with order shuffling and drop path
    torch.manual_seed(0)
    model = OverlapEncoder(cfg.replace(drop_path=0.1)).train()
    out = model(*_args(toy2))
    y_q, y_t = toy2["y_q"], toy2["y_t"]
    loss = overlap_loss(torch.cat([out["logit_q"], out["logit_t"]], 1), torch.cat([y_q, y_t], 1))
    loss.backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in model.parameters())


def test_presets_and_parameter_counts():
    cpu, paper = preset("cpu"), OverlapEncoderConfig.preset("paper")
    assert cpu.enc_channels == (32, 64, 128) and cpu.enc_depths == (1, 1, 2) and cpu.enc_patch_size[0] == 64
    assert paper.enc_channels == (32, 64, 128, 256, 512) and paper.enc_depths == (2, 2, 2, 6, 2)
    assert paper.dec_channels == (64, 64, 128, 256) and paper.enc_patch_size == (1024,) * 5
    assert cpu.out_channels == paper.out_channels == 64
    n_cpu, n_paper = count_parameters(OverlapEncoder(cpu)), count_parameters(OverlapEncoder(paper))
    assert 1e6 < n_cpu < 5e6 and 40e6 < n_paper < 60e6, (n_cpu, n_paper)
    with pytest.raises(ValueError):
        cpu.replace(stride=(2,))
    with pytest.raises(ValueError):
        preset("gpu")


def test_paper_preset_forward_small():
    torch.manual_seed(0)
    model = OverlapEncoder("paper").eval()
    batch = make_toy_overlap_batch(1, 128, generator=torch.Generator().manual_seed(0))
    out = model(*_args(batch))
    assert out["o_q"].shape == (1, 128, 64) and bool(torch.isfinite(out["logit_t"]).all())


# ------------------------------------------------------------------------------------------------
# Labels, loss, F1
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# Learning test
# ------------------------------------------------------------------------------------------------


def _auc(scores: torch.Tensor, labels: torch.Tensor) -> float:
    s, y = scores.flatten(), labels.flatten() > 0.5
    rank = torch.empty_like(s)
    rank[s.argsort()] = torch.arange(1, s.numel() + 1, dtype=s.dtype)
    npos, nneg = y.sum().item(), (~y).sum().item()
    return ((rank[y].sum().item() - npos * (npos + 1) / 2) / (npos * nneg))


def test_cpu_preset_learns_overlap_on_a_toy_task():
    """Q = a random box-with-bump surface, T = a half-space cut of it (20-50 % of the surface, cut normal
    = a random signed model axis jittered), rotated by up to 30 deg, noised, re-centred. Q's labels depend on
    which side T shows, so beating the trivial F1 on Q needs the cross-cloud exchange. 100 steps of
    AdamW (batch 8 x 128 points per cloud); the grid is matched to that density (0.05, spacing ~0.1).
    Numbers on the 2-core dev box (1 thread, shared): ~45-60 s, F1_q ~0.77 vs trivial 0.64, AUC ~0.82.
    """
    torch.manual_seed(0)
    toy = dict(eps=0.1, visible=(0.2, 0.5), max_angle=30.0, axis_cuts=True)
    model = OverlapEncoder(preset("cpu").replace(grid_size=0.05))
    steps = 100
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: min(1.0, (i + 1) / 10) * 0.5 * (1 + math.cos(math.pi * min(i, steps) / steps))
    )
    gen = torch.Generator().manual_seed(1000)
    held_out = make_toy_overlap_batch(24, 128, generator=torch.Generator().manual_seed(123), **toy)
    t0 = time.time()
    for _ in range(steps):
        b = make_toy_overlap_batch(8, 128, generator=gen, **toy)
        out = model(*_args(b))
        loss = overlap_loss(torch.cat([out["logit_q"], out["logit_t"]], 1), torch.cat([b["y_q"], b["y_t"]], 1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    train_s = time.time() - t0
    model.eval()
    with torch.no_grad():
        out = model(*_args(held_out))
    f1_q = overlap_f1(out["logit_q"], held_out["y_q"])
    f1_t = overlap_f1(out["logit_t"], held_out["y_t"])
    p_q, p_t = held_out["y_q"].mean().item(), held_out["y_t"].mean().item()
    base_q, base_t = 2 * p_q / (1 + p_q), 2 * p_t / (1 + p_t)  # best constant predictor: all positive
    auc_q = _auc(out["logit_q"], held_out["y_q"])
    print(
        f"\ntoy overlap: {steps} steps in {train_s:.0f} s; Q: F1 {f1_q['f1']:.3f} (P {f1_q['precision']:.2f} "
        f"R {f1_q['recall']:.2f}) vs trivial {base_q:.3f}, AUC {auc_q:.3f}; T: F1 {f1_t['f1']:.3f} vs trivial {base_t:.3f}"
    )
    assert f1_q["f1"] > base_q + 0.06
    assert auc_q > 0.75
    assert f1_t["f1"] > base_t - 0.02  # T is mostly overlap: at least as good as "all positive"
