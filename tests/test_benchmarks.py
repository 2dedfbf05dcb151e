"""The benchmark helpers whose numbers go into docs/: setting specs and the flow's FLOP count."""

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.bench_flow_roofline import _ShapeLog, attention_flops
from benchmarks.bench_presets import parse_candidate, setting_from_spec
from flose.errors import FloseInputError
from flose.flow.dit import DiTConfig, FlowCondition, FlowDiT
from flose.inference.config import InferenceConfig


def test_setting_spec_sets_inference_and_solver_fields_on_its_base_preset():
    cfg = setting_from_spec("base=fast,seed=2,refine_merge=0.3,solver.icp_iterations=20,solver.inlier_threshold=7.5")
    fast = InferenceConfig.preset("fast")
    assert (cfg.hypotheses, cfg.points, cfg.seed, cfg.refine_merge) == (fast.hypotheses, fast.points, 2, 0.3)
    assert cfg.solver_params.icp_iterations == 20 and cfg.solver_params.inlier_threshold == 7.5
    assert cfg.solver_params.ransac_iterations == fast.solver_params.ransac_iterations
    assert setting_from_spec("").matching_preset() == "accurate"
    assert parse_candidate("refine_exit=None,flips=False,select=depth") == {"refine_exit": None, "flips": False,
                                                                            "select": "depth"}
    with pytest.raises(FloseInputError):
        setting_from_spec("hypotheses=0")
    with pytest.raises(TypeError):
        setting_from_spec("solver.no_such_field=1")


@pytest.mark.parametrize("target_only", [True, False])
def test_attention_flops_equal_what_the_counter_sees_on_the_math_attention_path(target_only):
    torch.manual_seed(0)
    flow = FlowDiT(DiTConfig.preset("tiny", depth=2)).eval()
    B, N, D = 3, 8, flow.config.width
    cond = FlowCondition(torch.randn(B, 2 * N, D), N)
    x, t = torch.randn(B, 2 * N, 3), torch.full((B,), 0.5)
    log = _ShapeLog()
    with torch.no_grad(), sdpa_kernel(SDPBackend.MATH):
        with log:
            flow(x, t, cond, target_only=target_only)
        with FlopCounterMode(display=False) as math:
            flow(x, t, cond, target_only=target_only)
    matmuls = sum(2 * m * k * n * c for (m, k, n), c in log.shapes.items())
    assert matmuls > 0 and math.get_total_flops() == matmuls + attention_flops(B, N, D, 2, target_only)


def _run_file(path, rows):
    import json

    settings = [{"name": n, "proposals": "flow", "config": cfg.to_dict(),
                 "datasets": {"heldout": {"ar": ar, "seconds_per_object": {"total": 1.0}}}} for n, cfg, ar in rows]
    path.write_text(json.dumps({"threads": 1, "datasets": ["heldout"], "settings": settings}))
    return path


def test_seeds_table_pools_seeds_per_setting_and_refuses_a_seed_that_disagrees(tmp_path):
    from benchmarks.seeds_table import collect, setting_name

    acc, fast = InferenceConfig.preset("accurate"), InferenceConfig.preset("fast")
    a = _run_file(tmp_path / "a.json", [("", acc, 0.9), ("f", fast, 0.6)])
    b = _run_file(tmp_path / "b.json", [("seed=1", acc.replace(seed=1), 0.8), ("h12", acc.replace(hypotheses=12), 0.7)])
    t = collect([("m", a), ("m", b)])
    assert t[("m", "accurate", "flow")]["heldout"] == {0: (0.9, 1.0), 1: (0.8, 1.0)}
    assert t[("m", "fast", "flow")]["heldout"] == {0: (0.6, 1.0)}
    assert setting_name(acc.replace(hypotheses=12, seed=2).to_dict()) == "hypotheses=12"
    c = _run_file(tmp_path / "c.json", [("", acc, 0.5)])
    with pytest.raises(SystemExit, match="seed 0"):
        collect([("m", a), ("m", c)])
    old = acc.to_dict()
    del old["refine_merge"]
    with pytest.raises(SystemExit, match="older code"):
        setting_name(old)
