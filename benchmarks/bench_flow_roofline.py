"""How close the flow's forward pass is to what one CPU core can do: FLOPs, seconds, and this core's matmul peak.

    python -m benchmarks.bench_flow_roofline [--checkpoint RUN] [--samples 16] [--points 128] [--forwards-per-object 1]
        [--out benchmarks/results/flow_roofline.json]

One thread. The forward is the one ``flose predict`` runs on a CPU at the accurate preset: one chunk of 16 samples
x 2N = 256 points (``CPU_FLOW_POINTS``), T rows only in the last block. The accurate preset does one such forward
per object (8 hypotheses x K = 2 Euler steps = 16 samples); the previous one (16 hypotheses) did 2. Measured, in one process, interleaved round by round so that the load
of the machine falls on all of them alike:

- ``forward``: CPU seconds of the whole forward (``time.process_time``), median over the rounds;
- ``flops``: its floating-point operations: the matrix products (every ``mm`` / ``addmm`` the forward runs, shape
  by shape; ``torch.utils.flop_counter.FlopCounterMode`` gives the same total and is kept as a check) plus the
  attention (``4 x queries x keys x width`` per sample and attention call: QK^T and AV, counted from the shapes,
  because the counter does not see the CPU's fused attention kernel); element-wise work is not counted;
- per-op CPU time of one forward from ``torch.profiler`` (self time), grouped into matrix products, attention
  and the rest (norms, modulation, GELU, copies);
- ``own_shapes``: the same matrix products alone, each shape the forward multiplies timed in a loop of its own;
- ``peak``: a 1024 x 1024 x 1024 float32 product, the most this core gives in one thread.

The flow's time per object cannot fall below ``flops per object / peak`` without fewer FLOPs (fewer samples, points,
steps, or a smaller network). docs/speed.md#how-far-the-flow-is-from-the-cores-peak.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections import Counter
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from flose.checkpoint import load_checkpoint
from flose.flow.dit import FlowCondition
from flose.inference.estimator import DEFAULT_CHECKPOINT
from flose.io.files import write_json

MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::matmul", "aten::linear", "aten::baddbmm")
ATTENTION_OPS = ("aten::_scaled_dot_product_flash_attention_for_cpu", "aten::scaled_dot_product_attention",
                 "aten::_scaled_dot_product_attention_math")


class _ShapeLog(torch.utils._python_dispatch.TorchDispatchMode):
    """Records the (m, k, n) of every 2-D matrix product (mm / addmm) the wrapped code runs."""

    def __init__(self):
        super().__init__()
        self.shapes: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        if name in ("mm", "addmm"):
            a, b = (args[0], args[1]) if name == "mm" else (args[1], args[2])
            self.shapes[(a.shape[0], a.shape[1], b.shape[1])] += 1
        return func(*args, **(kwargs or {}))


def attention_flops(B: int, N: int, D: int, depth: int, target_only: bool = True) -> int:
    """FLOPs of QK^T and AV of every attention call of one forward (B samples, N points per part, width D)."""
    per_layer = 2 * 4 * N * N * D + 4 * (2 * N) * (2 * N) * D  # part (Q and T separately) + global
    last = 2 * 4 * N * N * D + 4 * N * (2 * N) * D if target_only else per_layer  # only T rows ask
    return B * ((depth - 1) * per_layer + last)


def _cpu_seconds(fn, repeats: int) -> float:
    t0 = time.process_time()
    for _ in range(repeats):
        fn()
    return (time.process_time() - t0) / repeats


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None, help="run directory (default: the packaged checkpoint)")
    ap.add_argument("--samples", type=int, default=16, help="samples in the chunk (accurate preset: 16)")
    ap.add_argument("--points", type=int, default=128, help="N per part (accurate preset: 128)")
    ap.add_argument("--forwards-per-object", type=int, default=1,
                    help="chunk forwards per object: H x K / samples (accurate: 8 x 2 / 16 = 1; previous accurate: 2)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_checkpoint(a.checkpoint or DEFAULT_CHECKPOINT)
    flow = model.flow.eval()
    B, N, D = a.samples, a.points, flow.config.width
    g = torch.Generator().manual_seed(0)
    cond = FlowCondition(torch.randn(B, 2 * N, D, generator=g), N)
    x, t = torch.randn(B, 2 * N, 3, generator=g), torch.full((B,), 0.5)

    def forward():
        return flow(x, t, cond, target_only=True)

    with torch.no_grad():
        forward()  # warm-up
        with FlopCounterMode(display=False) as fc:
            forward()
        counted = fc.get_total_flops()
        log = _ShapeLog()
        with log:
            forward()
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            forward()
        groups = Counter()
        for ev in prof.key_averages():
            kind = "matmul" if ev.key in MATMUL_OPS else "attention" if ev.key in ATTENTION_OPS else "other"
            groups[kind] += ev.self_cpu_time_total / 1e6
        mats = {s: (torch.randn(s[0], s[1], generator=g), torch.randn(s[1], s[2], generator=g)) for s in log.shapes}
        big = (torch.randn(1024, 1024, generator=g), torch.randn(1024, 1024, generator=g))
        fwd_s, own_s, peak_s = [], [], []
        for _ in range(a.rounds):
            fwd_s.append(_cpu_seconds(forward, a.repeats))
            own_s.append(sum(n * _cpu_seconds(lambda m=mats[s]: torch.mm(*m), a.repeats) for s, n in log.shapes.items()))
            peak_s.append(_cpu_seconds(lambda: torch.mm(*big), max(1, a.repeats // 2)))
    fwd, own, peak = statistics.median(fwd_s), statistics.median(own_s), statistics.median(peak_s)
    own_flops = sum(2 * m * k * n * c for (m, k, n), c in log.shapes.items())
    att_flops = attention_flops(B, N, D, flow.config.depth)
    flops = own_flops + att_flops
    peak_gflops = 2 * 1024 ** 3 / peak / 1e9
    prof_total = sum(groups.values())
    res = {
        "checkpoint": a.checkpoint or "packaged", "samples": B, "points": N, "width": D, "depth": flow.config.depth,
        "flops_per_forward": flops, "attention_flops_per_forward": att_flops, "flop_counter_total": counted,
        "forward_cpu_s": round(fwd, 4), "forward_gflops": round(flops / fwd / 1e9, 1),
        "forward_cpu_s_rounds": [round(s, 4) for s in fwd_s],
        "matmul_flops_per_forward": own_flops, "matmul_shapes": {f"{m}x{k}x{n}": c for (m, k, n), c in log.shapes.items()},
        "own_shapes_cpu_s": round(own, 4), "own_shapes_gflops": round(own_flops / own / 1e9, 1),
        "peak_gflops": round(peak_gflops, 1), "peak_gflops_rounds": [round(2 * 1024 ** 3 / s / 1e9, 1) for s in peak_s],
        "profile_share": {k: round(v / prof_total, 3) for k, v in groups.items()},
        "per_object": {"forwards": a.forwards_per_object, "flow_cpu_s": round(a.forwards_per_object * fwd, 3),
                       "floor_at_peak_s": round(a.forwards_per_object * flops / (peak_gflops * 1e9), 3)},
    }
    print(json.dumps(res, indent=1))
    if a.out:
        write_json(a.out, res)


if __name__ == "__main__":
    main()
