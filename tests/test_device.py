"""Device and dtype correctness: the inference path and the training steps under bf16 autocast (CPU), every
tensor and generator of the flow following the model's device (checked on ``meta``), gradient checkpointing
exact, and (``-m cuda``) the same poses on a GPU as on the CPU.

Why ``meta`` catches device bugs without a GPU: a meta tensor has a device but no data, and torch refuses to mix it
with a CPU tensor in one op (``cat``, ``+``, ``linear``) exactly as it refuses CPU + CUDA. A tensor created without
``device=`` (a frequency table, a time step, part ids, the noise drawn from a CPU generator and not moved) is a CPU
tensor and raises at its first use; on a CPU-only machine the same bug is invisible.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.flow import dit as dit_module
from flose.flow.cfm import cfm_loss, euler_sample, noise_like, sample_time
from flose.flow.dit import DiTConfig, FlowDiT
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator
from flose.inference.dataset import image_requests
from flose.io.bop import BopDataset
from flose.model import FloseModel
from flose.training import train



def cuda(test):
    """``@pytest.mark.cuda`` (``pytest -m cuda`` selects them), skipped before any fixture runs without a GPU."""
    return pytest.mark.cuda(pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU")(test))


def _requests(data):
    ds = BopDataset(data)
    sc = ds.scene_ids("test")[0]
    im = ds.image_ids("test", sc)[0]
    return image_requests(ds, "test", sc, im, ds.targets("test"), "gt", None)[1]


def _flow_linear_dtypes(est: PoseEstimator) -> list:
    """Records the output dtype of the flow's attention projections while estimating."""
    seen = []
    for blk in est.model.flow.blocks:
        blk.global_attn.qkv.register_forward_hook(lambda m, i, o: seen.append(o.dtype))
    return seen


def test_precision_is_validated():
    with pytest.raises(FloseInputError, match="precision"):
        InferenceConfig(precision="fp16")
    assert InferenceConfig.preset("paper").precision == "fp32"


def test_bf16_inference_runs_the_whole_path_on_cpu(tiny_run):
    data, run = tiny_run
    torch.set_num_threads(1)
    reqs = _requests(data)
    out = {}
    for prec in ("fp32", "bf16"):
        est = PoseEstimator(run, InferenceConfig.preset("paper", steps=2, precision=prec))
        dtypes = _flow_linear_dtypes(est)
        out[prec] = est.estimate(reqs)
        # the autocast really was on (and only when asked for)
        assert set(dtypes) == {torch.bfloat16 if prec == "bf16" else torch.float32}, dtypes
    for a, b in zip(out["fp32"], out["bf16"]):
        # (a 4-step tiny model proposes near-degenerate clouds: the solver may fail on both; the path must not)
        assert np.isfinite(b.R).all() and np.isfinite(b.t).all() and np.isfinite(b.T_hat_mm).all()
        # the same network in bf16: T_hat close to float32's (the model frame, mm; the object is ~tens of mm)
        d = float(np.abs(a.T_hat_mm - b.T_hat_mm).max())
        assert 0 < d < 0.1 * float(reqs[0].diameter), d


def test_one_training_step_of_each_phase_under_bf16_autocast(tiny_run, tmp_path):
    data, _ = tiny_run
    torch.set_num_threads(1)
    c = FloseConfig.preset_config("tiny")
    logs = {}
    for amp in ("fp32", "bf16"):
        cfg = dataclasses.replace(c, train=dataclasses.replace(c.train, steps_encoder=1, steps_flow=1, amp=amp))
        rep = train(cfg, data, "train_pbr", tmp_path / amp, progress=False, device="cpu")
        logs[amp] = {ph: rep[ph]["last"] for ph in ("encoder", "flow")}
    for ph in ("encoder", "flow"):
        a, b = logs["fp32"][ph], logs["bf16"][ph]
        assert np.isfinite(b["loss"]) and np.isfinite(b["grad_norm"]) and b["grad_norm"] > 0
        # the first step's loss is that of zero-initialised heads (no dtype in it); its gradient is not
        assert a["grad_norm"] != b["grad_norm"]  # bf16 really ran ...
        assert abs(a["grad_norm"] - b["grad_norm"]) < 0.1 * a["grad_norm"]  # ... and computed the same step
        assert abs(a["loss"] - b["loss"]) < 0.05 * abs(a["loss"]) + 1e-3


def _meta_batch(cfg, B=2, N=32):
    def r(*s):
        return torch.empty(*s, device="meta")

    b = {k: r(B, N, 3) for k in ("q", "q_nrm", "t", "t_nrm", "t_r")}
    b["feat_q"], b["feat_t"] = r(B, N, cfg.feat_dim), r(B, N, cfg.feat_dim)
    return b


def test_flow_sampling_and_loss_follow_the_models_device():
    """The flow on ``meta`` with the noise and times drawn by a CPU generator (as FlowProposer and the trainer draw
    them): every tensor must end up on the model's device. The encoder's point serialisation reads values (data
    dependent), so it cannot run on meta; the flow half does (features given), which is where generators live."""
    cfg = dataclasses.replace(FloseConfig.preset_config("tiny"), use_overlap=False)
    model = FloseModel(cfg).to("meta")
    batch = _meta_batch(cfg)
    g = torch.Generator(device="cpu").manual_seed(0)
    t_hat = model.sample(batch, 2, generator=g)  # FlowProposer's call
    assert t_hat.device.type == "meta" and t_hat.shape == batch["t"].shape
    model.train()
    cond = model.condition(batch, grad=True)
    x0 = torch.cat([batch["q"], batch["t_r"]], 1)
    loss, _ = cfm_loss(model.flow.velocity_fn(cond), x0, batch["q"].shape[1], sample_time(2, g, device="meta"),
                       noise_like(x0, g))
    loss.backward()
    assert all(p.grad is not None and p.grad.device.type == "meta" for p in model.flow.parameters() if p.requires_grad)
    # the check has teeth: noise left on the CPU generator's device fails at its first use
    x1_cpu = torch.randn(2, 64, 3, generator=g)
    with pytest.raises(RuntimeError, match="device"):
        euler_sample(model.flow.velocity_fn(model.condition(batch)), x1_cpu, batch["q"], 1)


def _tiny_dit(grad_checkpoint: bool) -> FlowDiT:
    torch.manual_seed(0)
    m = FlowDiT(DiTConfig.preset("tiny", depth=2, grad_checkpoint=grad_checkpoint))
    with torch.no_grad():  # adaLN-Zero starts every block as the identity: give the blocks something to do
        for p in m.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return m.train()


def test_grad_checkpoint_recomputes_the_blocks_and_gives_the_same_loss_and_grads(monkeypatch):
    torch.set_num_threads(1)
    calls = []
    real = dit_module.checkpoint
    monkeypatch.setattr(dit_module, "checkpoint", lambda *a, **k: calls.append(1) or real(*a, **k))
    g = torch.Generator().manual_seed(1)
    B, N = 2, 24
    plain, ckpt = _tiny_dit(False), _tiny_dit(True)
    fd = plain.config.feat_dim
    feats, coords, normals = (torch.randn(B, 2 * N, d, generator=g) for d in (fd, 3, 3))
    x0, noise = torch.randn(B, 2 * N, 3, generator=g), torch.randn(B, 2 * N, 3, generator=g)
    t = sample_time(B, g)
    res = []
    for m in (plain, ckpt):
        calls.clear()
        loss, _ = cfm_loss(m.velocity_fn(m.prepare(feats, coords, normals, N)), x0, N, t, noise)
        loss.backward()
        res.append((loss.detach(), {k: p.grad.clone() for k, p in m.named_parameters()}, len(calls)))
    (l0, g0, n0), (l1, g1, n1) = res
    assert n0 == 0 and n1 == len(ckpt.blocks)  # checkpointing really was on, once per block
    assert torch.equal(l0, l1)
    for k in g0:
        assert torch.allclose(g0[k], g1[k], atol=1e-6, rtol=1e-5), k
    assert max(float(v.abs().max()) for v in g0.values()) > 0
    # no checkpointing outside training (inference / eval) even when configured
    calls.clear()
    with torch.no_grad():
        ckpt.eval()(x0, t, ckpt.prepare(feats, coords, normals, N))
    assert not calls


def test_grad_checkpoint_is_on_in_the_flow_phase_of_the_trainer(monkeypatch):
    """The trainer's flow step (FloseModel.flow_loss, encoder frozen) goes through torch.utils.checkpoint."""
    calls = []
    real = dit_module.checkpoint
    monkeypatch.setattr(dit_module, "checkpoint", lambda *a, **k: calls.append(1) or real(*a, **k))
    c = FloseConfig.preset_config("tiny")
    cfg = dataclasses.replace(c, use_overlap=False, flow=dataclasses.replace(c.flow, grad_checkpoint=True))
    model = FloseModel(cfg).train()
    model.encoder.eval()
    g = torch.Generator().manual_seed(0)
    B, N = 2, 16
    batch = {k: torch.randn(B, N, 3, generator=g) for k in ("q", "q_nrm", "t", "t_nrm", "t_r")}
    batch["feat_q"], batch["feat_t"] = torch.randn(B, N, cfg.feat_dim), torch.randn(B, N, cfg.feat_dim)
    loss, _ = model.flow_loss(batch, generator=g)
    loss.backward()
    assert len(calls) == len(model.flow.blocks)


@cuda
def test_gpu_gives_the_cpus_poses(tiny_run):
    data, run = tiny_run
    reqs = _requests(data)
    a = PoseEstimator(run, InferenceConfig.preset("paper", steps=2)).estimate(reqs)
    for prec in ("fp32", "bf16"):
        b = PoseEstimator(run, InferenceConfig.preset("paper", steps=2, device="cuda", precision=prec)).estimate(reqs)
        for x, y in zip(a, b):
            assert y.status != "failed"
            tol = 1e-3 if prec == "fp32" else 0.1
            assert float(np.abs(x.T_hat_mm - y.T_hat_mm).max()) < tol * float(reqs[0].diameter)


@cuda
def test_gpu_training_step_of_each_phase(tiny_run, tmp_path):
    data, _ = tiny_run
    c = FloseConfig.preset_config("tiny")
    for amp in ("fp32", "bf16"):
        cfg = dataclasses.replace(c, train=dataclasses.replace(c.train, steps_encoder=1, steps_flow=1, amp=amp))
        rep = train(cfg, data, "train_pbr", tmp_path / amp, progress=False, device="cuda")
        for ph in ("encoder", "flow"):
            assert np.isfinite(rep[ph]["last"]["loss"]) and rep[ph]["last"]["grad_norm"] > 0


