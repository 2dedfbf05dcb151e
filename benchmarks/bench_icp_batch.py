"""Batched ICP (``flose.registration.icp_batch``) vs one problem at a time (``icp``), same problems, same run.

    python -m benchmarks.bench_icp_batch [--objects 1,6,7,4] [--hypotheses 1,4,16,64] [--n 256] [--out FILE.json]

What the pipeline does with H hypotheses per object: every object of an image has H ICP problems (the same
observed points T, different starting poses) against its own model. Problems here: a built-in object seen from
600-900 mm (N visible points with 0.5 mm noise, ``tests.helpers.synthetic_problems.make_problem``), H starts each
rotated by 3-40 deg about the object's centre and shifted by up to 20 mm from the true pose (the spread of the
RANSAC poses of a weak flow). Reported: milliseconds per problem (best of 3 repeats) one at a time and batched,
their ratio, mean ICP iterations, target points KD-queried per iteration (the rest reuse their candidates), and
the largest difference between the two results (they must agree).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from flose.synth.objects import builtin_objects
from flose.geometry.rigid import axis_angle_to_R, compose
from flose.registration import IcpJob, ModelIndex, SolverParams, icp, icp_batch
from tests.helpers.synthetic_problems import make_problem


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="1,6,7,4", help="built-in object ids: one image with these objects")
    ap.add_argument("--hypotheses", default="1,4,16,64")
    ap.add_argument("--n", type=int, default=256, help="observed points per object (the flow's N)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    objects = {m.obj_id: m for m, _ in builtin_objects()}
    rng = np.random.default_rng(0)
    probs = [make_problem(objects[int(o)], rng, n=a.n, outlier_frac=0.0) for o in a.objects.split(",")]
    index = [ModelIndex(p.Q, p.Q_normals) for p in probs]
    params = SolverParams()
    report = {"cpus": os.cpu_count(), "load_average": os.getloadavg(), "n_points": a.n, "objects": a.objects, "rows": {}}
    for H in [int(h) for h in a.hypotheses.split(",")]:
        jobs = []
        for p, mi in zip(probs, index):
            for _ in range(H):
                dR = axis_angle_to_R(rng.normal(size=3), np.radians(rng.uniform(3, 40)))
                c = p.T_hat.mean(0)
                R0, t0 = compose(dR, c + rng.uniform(-20, 20, 3) - dR @ c, p.R_gt, p.t_gt)
                jobs.append(IcpJob(p.T, mi, R0, t0))
        one, bat = [], []
        for _ in range(a.repeats):
            t = time.perf_counter()
            r1 = [icp(j.T, j.model, j.R0, j.t0, params) for j in jobs]
            one.append(time.perf_counter() - t)
            t = time.perf_counter()
            rb = icp_batch(jobs, params)
            bat.append(time.perf_counter() - t)
        diff = max(float(np.abs(x.R - y.R).max() + np.abs(x.t - y.t).max()) for x, y in zip(r1, rb))
        row = {"problems": len(jobs), "ms_per_problem_one_at_a_time": 1000 * min(one) / len(jobs),
               "ms_per_problem_batched": 1000 * min(bat) / len(jobs), "speedup": min(one) / min(bat),
               "mean_iterations": float(np.mean([x.iterations for x in rb])), "max_pose_difference": diff,
               "kd_queried_points_per_iteration": float(sum(x.queried for x in rb) / max(1, sum(x.iterations + 1 for x in rb)))}
        report["rows"][f"H={H}"] = row
        print(f"H={H:3d} ({len(jobs)} problems): one at a time {row['ms_per_problem_one_at_a_time']:.1f} ms, batched "
              f"{row['ms_per_problem_batched']:.1f} ms per problem (x{row['speedup']:.2f}), "
              f"{row['mean_iterations']:.0f} iterations, {row['kd_queried_points_per_iteration']:.0f} of {a.n} points "
              f"KD-queried per iteration, max difference {diff:.1e}", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
