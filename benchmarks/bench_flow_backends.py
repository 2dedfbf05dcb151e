"""The packaged flow model's forward at the accurate preset's CPU chunk (16 samples x 2 x 128 points, T rows only)
in eager fp32, under ``torch.compile`` (inductor) and with int8 dynamic quantisation of its DiT blocks' linear
layers; CPU seconds per forward, interleaved rounds, and each variant's largest output difference from eager.

    python -m benchmarks.bench_flow_backends [--rounds 3] [--repeats 10] [--no-compile]

One thread. Compiling takes minutes (its wall time is printed). int8 uses ``torch.ao.quantization.quantize_dynamic``
(deprecated in torch; measured, not used by flose: docs/speed.md#levers-that-did-not-pay). Results:
benchmarks/results/flow_backends.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
import warnings

import torch

from flose.checkpoint import load_checkpoint
from flose.flow.dit import FlowCondition
from flose.inference.estimator import DEFAULT_CHECKPOINT


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--no-compile", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    flow = model.flow.eval()
    B, N = 16, 128
    g = torch.Generator().manual_seed(0)
    cond = FlowCondition(torch.randn(B, 2 * N, flow.config.width, generator=g), N)
    x, t = torch.randn(B, 2 * N, 3, generator=g), torch.full((B,), 0.5)
    variants = {"eager": flow}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q = copy.deepcopy(flow)
        for i, blk in enumerate(q.blocks):  # in_proj is read as a weight matrix: only the blocks are quantised
            q.blocks[i] = torch.ao.quantization.quantize_dynamic(blk, {torch.nn.Linear}, dtype=torch.qint8)
        variants["int8"] = q
    if not a.no_compile:
        variants["compiled"] = torch.compile(flow, dynamic=False)
    res = {k: {"ms": []} for k in variants}
    with torch.no_grad():
        ref = flow(x, t, cond, target_only=True)
        for k, f in variants.items():
            t0 = time.time()
            out = f(x, t, cond, target_only=True)
            res[k].update(first_call_wall_s=round(time.time() - t0, 2), max_abs_diff=float((out - ref).abs().max()),
                          mean_abs_output=float(ref.abs().mean()))
        for _ in range(a.rounds):
            for k, f in variants.items():
                t0 = time.process_time()
                for _ in range(a.repeats):
                    f(x, t, cond, target_only=True)
                res[k]["ms"].append(round((time.process_time() - t0) / a.repeats * 1000, 1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
