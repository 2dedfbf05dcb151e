"""Tests of the encoder Phi (flose.features.overlap.encoder): shapes, invariances, presets, a learning test."""

from __future__ import annotations

import math
import time

import pytest
import torch

from flose.features.overlap.config import OverlapEncoderConfig, preset
from flose.features.overlap.encoder import OverlapEncoder
from flose.features.overlap.levels import build_levels
from flose.features.overlap.losses import overlap_f1, overlap_loss
from tests.helpers.nn import count_parameters
from tests.helpers.toy_overlap import encoder_inputs, flat_clouds, make_toy_overlap_batch


def test_output_shapes_dtypes_and_features(cpu_model, toy2):
    out = cpu_model(*encoder_inputs(toy2))
    b, n = toy2["q_xyz"].shape[:2]
    f = cpu_model.feature_dim
    assert f == 64
    assert out["o_q"].shape == (b, n, f) and out["o_t"].shape == (b, n, f)
    assert out["logit_q"].shape == (b, n) and out["logit_t"].shape == (b, n)
    assert all(v.dtype == torch.float32 and bool(torch.isfinite(v).all()) for v in out.values())
    o_q, o_t = cpu_model.features(*encoder_inputs(toy2))
    assert torch.equal(o_q, out["o_q"]) and torch.equal(o_t, out["o_t"])  # deterministic in eval mode
    # Q and T of different sizes
    out2 = cpu_model(toy2["q_xyz"][:, :100], toy2["q_nrm"][:, :100], toy2["t_xyz"], toy2["t_nrm"])
    assert out2["logit_q"].shape == (b, 100) and out2["o_t"].shape == (b, n, f)


def test_autocast_bf16_cpu(cpu_model, toy2):
    # bf16 matmuls are emulated (slow) on CPUs without AVX512-BF16/AMX: keep this input tiny
    args = [a[:1, :48] for a in encoder_inputs(toy2)]
    ref = cpu_model(*args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = cpu_model(*args)
    for k in ref:
        assert out[k].dtype == torch.float32 and bool(torch.isfinite(out[k]).all())
        rel = (out[k] - ref[k]).norm() / ref[k].norm()
        assert rel < 0.1, (k, rel)


def test_permuting_inputs_permutes_outputs(cpu_model, toy2):
    q, qn, t, tn = (a.clone() for a in encoder_inputs(toy2))
    # add near-duplicate points so that several points share level-0 voxels (ties in the codes)
    q[:, 1::7] = q[:, ::7][:, : q[:, 1::7].shape[1]] + 1e-4
    qn[:, 1::7] = qn[:, ::7][:, : qn[:, 1::7].shape[1]]
    gen = torch.Generator().manual_seed(1)
    pq = torch.stack([torch.randperm(q.shape[1], generator=gen) for _ in range(q.shape[0])])
    pt = torch.stack([torch.randperm(t.shape[1], generator=gen) for _ in range(t.shape[0])])
    take = lambda a, p: torch.gather(a, 1, p[..., None].expand(-1, -1, a.shape[-1]))
    xyz, nrm, cloud, nc = flat_clouds(dict(q_xyz=q, q_nrm=qn, t_xyz=t, t_nrm=tn))
    lv0 = build_levels(xyz, nrm, cloud, nc, cpu_model.cfg)[0]
    assert lv0.num_voxels < lv0.num_points  # ties in the level-0 codes do occur
    ref = cpu_model(q, qn, t, tn)
    out = cpu_model(take(q, pq), take(qn, pq), take(t, pt), take(tn, pt))
    assert torch.allclose(out["o_q"], take(ref["o_q"], pq), atol=1e-4, rtol=1e-4)
    assert torch.allclose(out["o_t"], take(ref["o_t"], pt), atol=1e-4, rtol=1e-4)
    assert torch.allclose(out["logit_q"], torch.gather(ref["logit_q"], 1, pq), atol=1e-4, rtol=1e-4)


def test_samples_are_independent_and_q_sees_t(cpu_model, toy2):
    args = list(encoder_inputs(toy2))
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
    xyz, nrm, cloud, nc = flat_clouds(toy2)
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
    out = model(*encoder_inputs(toy2))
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
    n_cpu = count_parameters(OverlapEncoder(cpu), trainable_only=True)
    n_paper = count_parameters(OverlapEncoder(paper), trainable_only=True)
    assert 1e6 < n_cpu < 5e6 and 40e6 < n_paper < 60e6, (n_cpu, n_paper)
    with pytest.raises(ValueError):
        cpu.replace(stride=(2,))
    with pytest.raises(ValueError):
        preset("gpu")


def test_paper_preset_forward_small():
    torch.manual_seed(0)
    model = OverlapEncoder("paper").eval()
    batch = make_toy_overlap_batch(1, 128, generator=torch.Generator().manual_seed(0))
    out = model(*encoder_inputs(batch))
    assert out["o_q"].shape == (1, 128, 64) and bool(torch.isfinite(out["logit_t"]).all())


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
        out = model(*encoder_inputs(b))
        loss = overlap_loss(torch.cat([out["logit_q"], out["logit_t"]], 1), torch.cat([b["y_q"], b["y_t"]], 1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    train_s = time.time() - t0
    model.eval()
    with torch.no_grad():
        out = model(*encoder_inputs(held_out))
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
