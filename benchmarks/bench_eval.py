"""Evaluation speed on the BOP metric test vectors.

    python -m benchmarks.bench_eval --n 1000 [--out bench_eval.json]
    python -m benchmarks.bench_eval --kernels

Default: each of the 80 target images of ``../shared/testvectors/bop_metrics_dataset`` gets N/80 perturbed
copies of its estimate (all evaluated, n_top = 0); VSD renders every one. Reports seconds for MSSD+MSPD only and
for all three metrics.

``--kernels``: the metric functions alone on object 3 (630 symmetries) of the test vectors committed in
``tests/data/bop_metrics``: ``mssd_batch`` / ``mspd_batch`` on 1000 estimates and ``vsd_from_depths`` on the
renders' region of interest (was ``test_speed_report`` in the tests, which printed and asserted nothing).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from flose.conventions import VSD_TAUS
from flose.eval import metrics as M
from flose.eval import metrics_batch as MB
from flose.eval.evaluate import evaluate_results
from flose.geometry.rigid import axis_angle_to_R
from flose.geometry.symmetry import parse_symmetries, symmetry_transformations
from flose.io.results import read_results_csv
from flose.types import Estimate

REPO = Path(__file__).resolve().parents[1]
ROOT = REPO.parent / "shared" / "testvectors" / "bop_metrics_dataset"
VECTORS = REPO / "tests" / "data" / "bop_metrics"


def evaluation(n: int) -> dict:
    """Seconds of :func:`evaluate_results` on about ``n`` estimates, without and with VSD."""
    base = read_results_csv(ROOT / "results" / "vectors_bop-test.csv")
    rng = np.random.default_rng(0)
    per = max(1, -(-n // len(base)))  # ceil: at least N estimates
    ests = []
    for e in base:
        for _ in range(per):
            ax = rng.normal(size=3)
            R = axis_angle_to_R(ax, np.radians(rng.uniform(0, 10))) @ e.R
            ests.append(Estimate(e.scene_id, e.im_id, e.obj_id, float(rng.random()), R, e.t + rng.normal(size=3) * 5, e.time))
    res = {"n_estimates": len(ests)}
    for name, vsd in (("mssd_mspd", False), ("all_metrics", True)):
        t0 = time.perf_counter()
        s = evaluate_results(ROOT, "test", ests, progress=False, n_top=0, vsd=vsd)
        res[name + "_seconds"] = time.perf_counter() - t0
        assert s["num_estimates"] == len(ests)
    return res


def metric_kernels(n_est: int = 1000, n_vsd: int = 200, vectors: Path = VECTORS) -> dict:
    """Seconds of the metric kernels on object 3 (630 symmetries, 1730 vertices) of the test vectors."""
    import trimesh
    from PIL import Image

    cases = json.loads((vectors / "cases.json").read_text())
    c = next(c for c in cases if c["obj_id"] == 3 and (vectors / c["depth_file"]).is_file())
    info = json.loads((vectors / "models_info.json").read_text())["3"]
    Rs, ts = symmetry_transformations(parse_symmetries(info), 0.01)
    pts = np.asarray(trimesh.load(vectors / "models" / "obj_000003.ply", process=False).vertices, dtype=np.float64)
    Rg, tg = np.reshape(c["R_gt"], (3, 3)), np.asarray(c["t_gt"], dtype=np.float64)
    K = np.reshape(c["K"], (3, 3)).astype(np.float64)
    rng = np.random.default_rng(0)
    Re = np.stack([axis_angle_to_R(rng.normal(size=3), rng.uniform(0, 1) ** 2 * np.pi) @ Rg for _ in range(n_est)])
    te = tg + rng.normal(size=(n_est, 3)) * rng.uniform(0, 60.0, (n_est, 1))

    def depth(rel, scale=0.1):
        return np.array(Image.open(vectors / rel)).astype(np.float32) * np.float32(scale)

    t0 = time.perf_counter()
    MB.mssd_batch(Re, te, Rg, tg, pts, Rs, ts)
    t1 = time.perf_counter()
    MB.mspd_batch(Re, te, Rg, tg, K, pts, Rs, ts)
    t2 = time.perf_counter()
    d_test, d_gt, d_est = depth(c["depth_file"], c["depth_scale"]), depth(c["render_gt_file"]), depth(c["render_est_file"])
    ys, xs = np.nonzero((d_gt > 0) | (d_est > 0))
    crop = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    t3 = time.perf_counter()
    for _ in range(n_vsd):
        M.vsd_from_depths(d_est[crop], d_gt[crop], d_test[crop], K, 15.0, VSD_TAUS, info["diameter"],
                          offset=(xs.min(), ys.min()))
    t4 = time.perf_counter()
    return {"obj_id": 3, "symmetries": len(Rs), "vertices": len(pts), "n_estimates": n_est,
            "mssd_batch_seconds": t1 - t0, "mspd_batch_seconds": t2 - t1, "vsd_roi": list(d_gt[crop].shape),
            "vsd_ms_per_estimate": (t4 - t3) / n_vsd * 1e3}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--kernels", action="store_true", help="time the metric functions alone (committed vectors)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    res = metric_kernels(a.n) if a.kernels else evaluation(a.n)
    res["load_average"] = list(os.getloadavg())
    print(json.dumps(res, indent=2))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
