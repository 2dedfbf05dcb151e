"""Evaluation speed: score N estimates (all evaluated, n_top = 0) on the BOP metric test vectors.

    python -m benchmarks.bench_eval --n 1000 [--out bench_eval.json]

Each of the 80 target images gets N/80 perturbed copies of its estimate; VSD renders every one.
Reports seconds for MSSD+MSPD only and for all three metrics.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flose.io.bop import read_results_csv
from flose.types import Estimate
from flose.eval.evaluate import evaluate_results
from flose.geometry.rigid import axis_angle_to_R

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "testvectors" / "bop_metrics_dataset"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    base = read_results_csv(ROOT / "results" / "vectors_bop-test.csv")
    rng = np.random.default_rng(0)
    per = max(1, -(-a.n // len(base)))  # ceil: at least N estimates
    ests = []
    for e in base:
        for k in range(per):
            ax = rng.normal(size=3)
            R = axis_angle_to_R(ax, np.radians(rng.uniform(0, 10))) @ e.R
            ests.append(Estimate(e.scene_id, e.im_id, e.obj_id, float(rng.random()), R, e.t + rng.normal(size=3) * 5, e.time))
    res = {"n_estimates": len(ests)}
    for name, vsd in (("mssd_mspd", False), ("all_metrics", True)):
        t0 = time.perf_counter()
        s = evaluate_results(ROOT, "test", ests, progress=False, n_top=0, vsd=vsd)
        res[name + "_seconds"] = time.perf_counter() - t0
        assert s["num_estimates"] == len(ests)
    print(json.dumps(res, indent=2))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
