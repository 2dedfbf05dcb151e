"""Tests of the flow-matching part: encoder Xi, fusion, FlowDiT, CFM path / loss / Euler solver."""

from __future__ import annotations

import math

import pytest
import torch

from flose.flow.cfm import (
    anchored_path,
    cfm_loss,
    euler_sample,
    interpolate,
    noise_like,
    sample_time,
    velocity_target,
)
from flose.flow.dit import DiTConfig, FlowCondition, FlowDiT
from flose.flow.layers import Attention
from flose.flow.encoding import (
    COND_DIM,
    XI_DIM,
    PositionalEncoder,
    build_condition,
    fourier_embed,
    fuse_features,
    l2_normalize,
    make_flag,
    stack_parts,
)
from tests.helpers.nn import count_parameters


# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


def _randomize_zero_inits(model: FlowDiT, seed: int = 0, std: float = 0.05) -> FlowDiT:
    """Give the zero-initialised parameters (adaLN, head) random values so outputs are non-trivial."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if torch.count_nonzero(p) == 0:
                p.copy_(torch.randn(p.shape, generator=g) * std)
    return model


def _inputs(B: int, N: int, seed: int = 0, feat_dim: int = 64):
    g = torch.Generator().manual_seed(seed)
    M = 2 * N
    feats = l2_normalize(torch.randn(B, M, feat_dim, generator=g))
    coords = 0.3 * torch.randn(B, M, 3, generator=g)
    normals = l2_normalize(torch.randn(B, M, 3, generator=g))
    x_t = torch.randn(B, M, 3, generator=g)
    t = torch.rand(B, generator=g)
    return feats, coords, normals, x_t, t


def _rand_rot(g: torch.Generator) -> torch.Tensor:
    q = torch.randn(4, generator=g)
    w, x, y, z = q / q.norm()
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# --------------------------------------------------------------------------------------------------
# encoding
# --------------------------------------------------------------------------------------------------


def test_fourier_embed_widths_and_layout():
    x = torch.randn(2, 5, 3)
    e = fourier_embed(x)
    assert e.shape == (2, 5, 63) and e.dtype == torch.float32
    assert fourier_embed(torch.randn(7, 1)).shape == (7, 21)
    assert torch.equal(e[..., :3], x)  # raw value first
    for k in range(10):  # then sin / cos at 2^k, no factor pi
        base = 3 + 6 * k
        torch.testing.assert_close(e[..., base: base + 3], torch.sin(x * 2.0**k))
        torch.testing.assert_close(e[..., base + 3: base + 6], torch.cos(x * 2.0**k))
    assert fourier_embed(x, n_freqs=4).shape[-1] == 3 + 24
    assert fourier_embed(x.to(torch.bfloat16)).dtype == torch.float32


def test_positional_encoder_width_is_210():
    xi = PositionalEncoder()
    B, M = 2, 10
    P = xi(torch.randn(B, M, 3), torch.randn(B, M, 3), torch.randn(B, M, 3), make_flag(B, 4, 6))
    assert P.shape == (B, M, 210)
    assert xi.out_dim == 210 == XI_DIM
    assert COND_DIM == 274
    # flag block: raw flag value then its Fourier code
    fl = xi.slices["flag"]
    assert torch.equal(P[:, :4, fl.start], torch.zeros(B, 4))
    assert torch.equal(P[:, 4:, fl.start], torch.ones(B, 6))
    # x_t block holds the raw noisy coordinates first
    x_t = torch.randn(B, M, 3)
    P2 = xi(torch.zeros(B, M, 3), torch.zeros(B, M, 3), x_t, make_flag(B, 4, 6).squeeze(-1))
    assert torch.equal(P2[..., xi.slices["noisy"].start: xi.slices["noisy"].start + 3], x_t)
    C = build_condition(torch.randn(B, M, 64), P)
    assert C.shape == (B, M, 274)
    with pytest.raises(ValueError):
        build_condition(torch.randn(B, M + 1, 64), P)


def test_fuse_features_norms_and_ablations():
    g = torch.Generator().manual_seed(1)
    O = torch.randn(3, 50, 64, generator=g) * 7
    S = torch.randn(3, 50, 64, generator=g) * 0.01
    Fb = fuse_features(O, S)
    torch.testing.assert_close(Fb.norm(dim=-1), torch.ones(3, 50))
    torch.testing.assert_close(Fb, l2_normalize(l2_normalize(O) + l2_normalize(S)))
    # scale invariance per input (each is normalised first)
    torch.testing.assert_close(fuse_features(O * 3, S * 100), Fb, rtol=1e-5, atol=1e-6)
    # ablations
    torch.testing.assert_close(fuse_features(O, S, use_appearance=False), l2_normalize(O))
    torch.testing.assert_close(fuse_features(O, S, use_overlap=False), l2_normalize(S))
    torch.testing.assert_close(fuse_features(None, S, use_overlap=False), l2_normalize(S))
    torch.testing.assert_close(fuse_features(O, None, use_appearance=False), l2_normalize(O))
    z = fuse_features(O, S, use_overlap=False, use_appearance=False)
    assert z.shape == O.shape and torch.count_nonzero(z) == 0
    # eps-safe: zero rows and exactly opposite rows give zeros, never NaN
    O2, S2 = O.clone(), S.clone()
    O2[0, 0] = 0
    S2[0, 0] = 0
    S2[0, 1] = -O2[0, 1]
    F2 = fuse_features(O2, S2)
    assert torch.isfinite(F2).all()
    assert F2[0, 0].abs().max() == 0 and F2[0, 1].abs().max() < 1e-3
    with pytest.raises(ValueError):
        fuse_features(O, None)
    with pytest.raises(ValueError):
        fuse_features(O, S[:, :10])


def test_make_flag_and_stack_parts():
    f = make_flag(2, 3, 5)
    assert f.shape == (2, 8, 1) and f[:, :3].sum() == 0 and f[:, 3:].min() == 1
    s = stack_parts(torch.zeros(2, 3, 4), torch.ones(2, 5, 4))
    assert s.shape == (2, 8, 4) and s[:, 3:].min() == 1


# --------------------------------------------------------------------------------------------------
# attention building blocks
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n_query,n_target", [(16, 16), (10, 22)])
def test_part_attention_is_per_part(n_query, n_target):
    torch.manual_seed(0)
    att = Attention(32, 4, "part").eval()
    x = torch.randn(3, n_query + n_target, 32)
    y = att(x, n_query)
    x2 = x.clone()
    x2[:, n_query:] += torch.randn_like(x2[:, n_query:])  # perturb T rows only
    y2 = att(x2, n_query)
    torch.testing.assert_close(y2[:, :n_query], y[:, :n_query], rtol=0, atol=1e-6)
    assert (y2[:, n_query:] - y[:, n_query:]).abs().max() > 1e-2
    x3 = x.clone()
    x3[:, :n_query] += torch.randn_like(x3[:, :n_query])  # perturb Q rows only
    torch.testing.assert_close(att(x3, n_query)[:, n_query:], y[:, n_query:], rtol=0, atol=1e-6)
    # each part equals plain self-attention over that part alone (same weights)
    glob = Attention(32, 4, "global").eval()
    glob.load_state_dict(att.state_dict())
    torch.testing.assert_close(y[:, :n_query], glob(x[:, :n_query]), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(y[:, n_query:], glob(x[:, n_query:]), rtol=1e-5, atol=1e-6)
    # the global block does mix the parts
    assert (glob(x2)[:, :n_query] - glob(x)[:, :n_query]).abs().max() > 1e-3


# --------------------------------------------------------------------------------------------------
# FlowDiT
# --------------------------------------------------------------------------------------------------


def test_flowdit_shapes_cache_and_literal_path_agree():
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("tiny"))).eval()
    B, N = 2, 12
    feats, coords, normals, x_t, t = _inputs(B, N)
    cond = model.prepare(feats, coords, normals, N)
    assert isinstance(cond, FlowCondition) and cond.h0.shape == (B, 2 * N, 32) and cond.h0.dtype == torch.float32
    v = model(x_t, t, cond)
    assert v.shape == (B, 2 * N, 3) and v.dtype == torch.float32 and torch.isfinite(v).all()
    # literal path: C = [F | Xi(coords, normals, x_t, flag)] rebuilt with the current x_t
    C = build_condition(feats, model.xi(coords, normals, x_t, make_flag(B, N, N)))
    torch.testing.assert_close(model(x_t, t, C, N), v, rtol=1e-5, atol=1e-6)
    # the cache is reusable across x_t and t
    x_t2 = torch.randn_like(x_t)
    C2 = build_condition(feats, model.xi(coords, normals, x_t2, make_flag(B, N, N)))
    torch.testing.assert_close(model(x_t2, 0.3, cond), model(x_t2, torch.full((B,), 0.3), C2, N), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError):  # stale C
        model(x_t2, t, C, N)
    with pytest.raises(ValueError):
        model(x_t, t, C)  # n_query missing
    torch.testing.assert_close(model.forward_parts(x_t, t, feats, coords, normals, N), v)
    torch.testing.assert_close(model.velocity_fn(cond)(x_t, t), v)
    # time matters, and the zero init gives v = 0 exactly
    assert (model(x_t, torch.zeros(B), cond) - model(x_t, torch.ones(B), cond)).abs().max() > 1e-4
    assert torch.count_nonzero(FlowDiT(DiTConfig.preset("tiny"))(x_t, t, cond)) == 0
    # repeat for several generations
    assert cond.repeat(3).h0.shape == (3 * B, 2 * N, 32)


def test_flowdit_unequal_parts():
    """Smoke test: unequal part sizes run and give finite velocities of the right shape."""
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("tiny"))).eval()
    feats, coords, normals, x_t, t = _inputs(2, 10)
    v = model(x_t, t, model.prepare(feats, coords, normals, n_query=7))
    assert v.shape == (2, 20, 3) and torch.isfinite(v).all()


def test_flowdit_permutation_equivariance_within_parts():
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("tiny", depth=2))).eval()
    B, N = 2, 16
    feats, coords, normals, x_t, t = _inputs(B, N, seed=3)
    g = torch.Generator().manual_seed(5)
    perm = torch.cat((torch.randperm(N, generator=g), N + torch.randperm(N, generator=g)))
    v = model(x_t, t, model.prepare(feats, coords, normals, N))
    vp = model(x_t[:, perm], t, model.prepare(feats[:, perm], coords[:, perm], normals[:, perm], N))
    torch.testing.assert_close(vp, v[:, perm], rtol=1e-4, atol=1e-5)
    # swapping a Q row with a T row is *not* a symmetry (Q/T embedding, flag, part attention)
    swap = torch.arange(2 * N)
    swap[0], swap[N] = N, 0
    vs = model(x_t[:, swap], t, model.prepare(feats[:, swap], coords[:, swap], normals[:, swap], N))
    assert (vs - v[:, swap]).abs().max() > 1e-4


def test_grad_checkpoint_matches():
    cfg = DiTConfig.preset("tiny", depth=2)
    m1 = _randomize_zero_inits(FlowDiT(cfg))
    m2 = FlowDiT(DiTConfig.preset("tiny", depth=2, grad_checkpoint=True))
    m2.load_state_dict(m1.state_dict())
    feats, coords, normals, x_t, t = _inputs(2, 8)
    outs = []
    for m in (m1, m2):
        m.train()
        v = m(x_t, t, m.prepare(feats, coords, normals, 8))
        v.square().sum().backward()
        outs.append((v.detach(), m.in_proj.weight.grad.clone()))
    torch.testing.assert_close(outs[0][0], outs[1][0])
    torch.testing.assert_close(outs[0][1], outs[1][1], rtol=1e-4, atol=1e-6)


def test_parameter_counts():
    with torch.device("meta"):
        paper = FlowDiT(DiTConfig.preset("paper"))
        cpu = FlowDiT(DiTConfig.preset("cpu"))
    n_paper, n_cpu = count_parameters(paper), count_parameters(cpu)
    # Pinned exactly, so that any change to the paper architecture is noticed: RPF's PointCloudDiT is ~43.1M;
    # ours adds adaLN-Zero gates + adaLN on the FF and a final adaLN (see flose.flow.dit).
    assert n_paper == 47_132_160
    assert 1.5e6 < n_cpu < 2.5e6
    assert paper.config.hidden == (512, 256)
    assert [type(m).__name__ for m in paper.head] == ["Linear", "SiLU", "Linear", "SiLU", "Linear"]
    assert paper.head[0].in_features == 512 and paper.head[2].out_features == 256 and paper.head[4].out_features == 3
    assert paper.in_proj.in_features == 274


def test_bf16_autocast_cpu_close_to_fp32():
    torch.manual_seed(0)
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("cpu")), std=0.02).eval()
    B, N = 1, 32
    feats, coords, normals, x_t, t = _inputs(B, N)
    with torch.no_grad():
        v32 = model(x_t, t, model.prepare(feats, coords, normals, N))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            cond = model.prepare(feats, coords, normals, N)
            v16 = model(x_t, t, cond)
    assert cond.h0.dtype == torch.float32 and v16.dtype == torch.float32
    assert torch.isfinite(v16).all()
    rel = (v16 - v32).norm() / v32.norm()
    assert rel < 5e-2, rel


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_autocast_cuda():
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("cpu"))).cuda().eval()
    feats, coords, normals, x_t, t = (a.cuda() for a in _inputs(2, 64))
    with torch.no_grad():
        v32 = model(x_t, t, model.prepare(feats, coords, normals, 64))
        with torch.autocast("cuda", dtype=torch.bfloat16):
            v16 = model(x_t, t, model.prepare(feats, coords, normals, 64))
    assert v16.dtype == torch.float32
    assert (v16 - v32).norm() / v32.norm() < 5e-2


# --------------------------------------------------------------------------------------------------
# CFM: time, path, loss, solver
# --------------------------------------------------------------------------------------------------


def test_sample_time_distributions():
    g = torch.Generator().manual_seed(0)
    t = sample_time(200_000, g)
    assert t.shape == (200_000,) and t.dtype == torch.float32
    assert t.min() >= 0.01 and t.max() <= 1.0
    ends = ((t < 0.1) | (t > 0.9)).float().mean()
    middle = ((t > 0.4) & (t < 0.6)).float().mean()
    assert ends > 5 * middle  # u-shaped
    # inverse-CDF check against the density a cosh(a(2t-1)) / sinh(a), a = 4 (unclamped part)
    a = 4.0
    cdf = lambda x: (math.sinh(a * (2 * x - 1)) / math.sinh(a) + 1) / 2  # noqa: E731
    assert abs(((t > 0.2) & (t < 0.3)).float().mean().item() - (cdf(0.3) - cdf(0.2))) < 3e-3
    torch.testing.assert_close(sample_time(16, torch.Generator().manual_seed(1)),
                               sample_time(16, torch.Generator().manual_seed(1)))
    tu = sample_time(100_000, g, kind="uniform", clamp=None)
    assert abs(tu.mean().item() - 0.5) < 0.01 and tu.min() < 0.01
    tl = sample_time(100_000, g, kind="logit_normal")
    assert abs(tl.mean().item() - 0.5) < 0.01 and ((tl > 0.4) & (tl < 0.6)).float().mean() > 0.2
    with pytest.raises(ValueError):
        sample_time(4, g, kind="nope")


def test_path_and_noise():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 10, 3, generator=g)
    x1 = noise_like(x0, g)
    assert x1.shape == x0.shape and x1.dtype == x0.dtype
    t = torch.tensor([0.0, 0.5, 1.0])
    xt = interpolate(x0, x1, t)
    torch.testing.assert_close(xt[0], x0[0])
    torch.testing.assert_close(xt[2], x1[2])
    torch.testing.assert_close(xt[1], 0.5 * (x0[1] + x1[1]))
    torch.testing.assert_close(velocity_target(x0, x1), x1 - x0)
    xa, va = anchored_path(x0, x1, t, n_query=4)
    assert torch.equal(xa[:, :4], x0[:, :4]) and torch.count_nonzero(va[:, :4]) == 0
    torch.testing.assert_close(xa[:, 4:], xt[:, 4:])
    big = noise_like(torch.zeros(100_000, 3), torch.Generator().manual_seed(2))
    assert abs(big.std().item() - 1) < 0.01


def test_cfm_loss_anchor_handling_and_oracle():
    g = torch.Generator().manual_seed(0)
    B, N = 2, 8
    x0 = torch.randn(B, 2 * N, 3, generator=g)
    noise = noise_like(x0, g)
    t = sample_time(B, g)
    seen = {}

    def oracle(x_t, tt):  # exact conditional velocity (x_t - x0) / t; 0 on the anchor
        seen["x_t"] = x_t
        v = (x_t - x0) / tt.view(-1, 1, 1)
        return torch.cat((torch.zeros_like(v[:, :N]), v[:, N:]), 1)

    loss, parts = cfm_loss(oracle, x0, N, t, noise)
    assert torch.equal(seen["x_t"][:, :N], x0[:, :N])  # anchor clean at every t
    assert loss.item() < 1e-9
    assert set(parts) >= {"loss", "loss_target", "loss_anchor", "v_pred_norm", "v_norm"}

    zero = lambda x_t, tt: torch.zeros_like(x_t)  # noqa: E731
    loss0, p0 = cfm_loss(zero, x0, N, t, noise)
    expect_t = (noise - x0)[:, N:].square().mean()
    torch.testing.assert_close(p0["loss_target"], expect_t)
    torch.testing.assert_close(loss0, expect_t / 2)  # Q rows count in the mean (target 0)
    assert p0["loss_anchor"].item() == 0
    loss_t, _ = cfm_loss(zero, x0, N, t, noise, anchor_in_loss=False)
    torch.testing.assert_close(loss_t, expect_t)
    mask = torch.ones(B, 2 * N, dtype=torch.bool)
    mask[:, -2:] = False
    lm, _ = cfm_loss(zero, x0, N, t, noise, anchor_in_loss=False, mask=mask)
    torch.testing.assert_close(lm, (noise - x0)[:, N:-2].square().mean())


def test_euler_oracle_recovers_x0_and_keeps_anchor():
    g = torch.Generator().manual_seed(0)
    B, N = 3, 20
    x0 = torch.randn(B, 2 * N, 3, generator=g)
    x1 = noise_like(x0, g)
    q = x0[:, :N]
    # K = 1 with v = x_t - x0: one step from t = 1 lands on x0 exactly
    T_hat, traj = euler_sample(lambda x, t: x - x0, x1, q, steps=1, return_trajectory=True)
    torch.testing.assert_close(T_hat, x0[:, N:], rtol=0, atol=1e-6)
    assert traj.shape == (2, B, 2 * N, 3)
    assert all(torch.equal(s[:, :N], q) for s in traj)
    torch.testing.assert_close(traj[0][:, N:], x1[:, N:])
    # K = 7 with the exact field (x_t - x0) / t: Euler is exact on straight paths
    calls = []

    def field(x, t):
        calls.append(t.clone())
        assert torch.equal(x[:, :N], q)
        return (x - x0) / t.view(-1, 1, 1)

    T7 = euler_sample(field, x1, q, steps=7)
    torch.testing.assert_close(T7, x0[:, N:], rtol=0, atol=1e-5)
    torch.testing.assert_close(torch.stack(calls)[:, 0], 1 - torch.arange(7) / 7)
    assert T7.shape == (B, N, 3)


def test_euler_with_model_runs_no_grad():
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("tiny")))
    feats, coords, normals, x_t, _ = _inputs(2, 8)
    cond = model.prepare(feats, coords, normals, 8)
    T_hat = euler_sample(model.velocity_fn(cond), torch.randn(2, 16, 3), coords[:, :8], steps=3)
    assert T_hat.shape == (2, 8, 3) and not T_hat.requires_grad


@pytest.mark.parametrize("n_query, n_target", [(8, 8), (5, 9)])
def test_target_only_forward_and_chunked_euler_match_the_full_pass(n_query, n_target):
    """The sampler's shortcuts (only the T rows of the last block; a batch in chunks) give the full pass's T_hat
    (up to float rounding: the matrix products have other shapes)."""
    model = _randomize_zero_inits(FlowDiT(DiTConfig.preset("tiny", depth=2))).eval()
    B, M = 4, n_query + n_target
    feats, coords, normals, x_t, t = _inputs(B, M)  # 2M rows; the first M used
    feats, coords, normals, x_t = feats[:, :M], coords[:, :M], normals[:, :M], x_t[:, :M]
    cond = model.prepare(feats, coords, normals, n_query)
    with torch.no_grad():
        full = model(x_t, t, cond)
        part = model(x_t, t, cond, target_only=True)
        assert part.shape == (B, n_target, 3)
        torch.testing.assert_close(part, full[:, n_query:], rtol=1e-5, atol=1e-6)
        q = coords[:, :n_query]
        ref = euler_sample(model.velocity_fn(cond), x_t, q, steps=2)
        fast = torch.cat([euler_sample(model.velocity_fn(FlowCondition(cond.h0[i:i + 3], n_query), target_only=True),
                                       x_t[i:i + 3], q[i:i + 3], steps=2) for i in range(0, B, 3)])
        torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)  # GEMM shapes differ: rounding


# --------------------------------------------------------------------------------------------------
# overfitting one fixed batch with the cpu preset
# --------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_overfit_one_fixed_batch_cpu_preset():
    """One fixed batch -- data, conditioning, times and noise all fixed -- must be fitted: the CFM loss
    drops >= 10x within about a minute of CPU time (the classic "overfit one batch" check of the whole
    model + loss + optimiser path, zero-initialised adaLN gates included)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    B, N = 4, 64
    # query: points on an ellipsoid of diameter ~1; target: a noisy partial re-sampling, rotated
    Q = l2_normalize(torch.randn(B, N, 3, generator=g)) * torch.tensor([0.5, 0.3, 0.15])
    Tr = Q[:, torch.randperm(N, generator=g)] + 0.005 * torch.randn(B, N, 3, generator=g)
    R = torch.stack([_rand_rot(g) for _ in range(B)])
    T = Tr @ R.transpose(1, 2)
    x0 = stack_parts(Q, Tr)
    coords = stack_parts(Q, T)
    normals = l2_normalize(torch.randn(B, 2 * N, 3, generator=g))
    feats = fuse_features(torch.randn(B, 2 * N, 64, generator=g), torch.randn(B, 2 * N, 64, generator=g))
    t = torch.tensor([0.05, 0.3, 0.7, 1.0])
    noise = noise_like(x0, g)

    model = FlowDiT(DiTConfig.preset("cpu"))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)

    def loss_now():
        cond = model.prepare(feats, coords, normals, N)
        return cfm_loss(model.velocity_fn(cond), x0, N, t, noise)

    # one intra-op thread: small matmuls, and far less sensitive to other processes on a 2-core box
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            l0 = loss_now()[0].item()
        steps, best = 0, l0
        while steps < 400:  # a step budget, not a time budget: the same steps on any machine
            loss, _ = loss_now()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            steps += 1
            best = min(best, loss.item())
            if l0 / best > 30:  # well past the 10x bar: stop early
                break
        with torch.no_grad():
            l1 = loss_now()[0].item()
    finally:
        torch.set_num_threads(threads)
    assert l0 > 0.1
    assert l0 / l1 >= 10, (l0, l1, steps)
