"""Pose solvers (flose.registration): our batched RANSAC / ICP vs Open3D's, at equal success rate.

    python -m benchmarks.bench_registration [--trials 50] [--objects 1,6,7] [--out results.json] [--quick]

Problems (tests.helpers.synthetic_problems): a random pose of a built-in asymmetric object (drill 196 mm,
bracket 156 mm, bunny 102 mm) seen from the camera origin at 600-900 mm; N = 1024 observed points of the
visible surface (0.5 mm sensor noise); correspondences T_hat = true model point + 1 mm noise, a fraction of
them replaced by random points of the model surface (wrong correspondences that still lie on the object);
plus the "fig5" scenario whose errors follow the paper's Fig. 5 curve (38 % within 1 % of the diameter, 88 %
within 10 %). Model points Q: 8192 surface samples with normals. Thresholds 10 mm (RANSAC inliers and ICP).
Success: rotation error < 2 deg and translation error < 2 mm of the model -> camera pose.

Every method sees the same problems. Times are wall-clock per object (median and 90th percentile over the
trials) plus process CPU time (all threads; less sensitive to other load, which is reported). Our solvers
run torch on 1 thread (``SolverParams.threads``); Open3D uses its own OpenMP threads.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch

from flose.synth.objects import builtin_objects
from flose.geometry.rigid import axis_angle_to_R, compose
from flose.registration import (ModelIndex, SolverParams, fpfh_ransac_icp, icp, o3d_icp, o3d_ransac, ransac,
                                ransac_batch, solve_pose)
from tests.helpers.synthetic_problems import make_problem, pose_errors

ROT_OK, TR_OK = 2.0, 2.0


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, (time.perf_counter() - w0) * 1e3, (time.process_time() - c0) * 1e3


def _ok(R, t, pr) -> tuple[bool, float, float]:
    rot, tr = pose_errors(R, t, pr)
    return bool(rot < ROT_OK and tr < TR_OK), rot, tr


def _summary(name: str, scenario: str, rows: list[dict], extra: dict | None = None) -> dict:
    ms = np.array([r["ms"] for r in rows])
    cpu = np.array([r["cpu_ms"] for r in rows])
    s = {"scenario": scenario, "method": name, "trials": len(rows),
         "success": float(np.mean([r["ok"] for r in rows])),
         "ms_median": float(np.median(ms)), "ms_p90": float(np.percentile(ms, 90)),
         "cpu_ms_median": float(np.median(cpu)),
         "rot_err_median": float(np.median([r["rot"] for r in rows])),
         "tr_err_median": float(np.median([r["tr"] for r in rows]))}
    if rows and "iterations" in rows[0]:
        s["iterations_median"] = float(np.median([r["iterations"] for r in rows]))
    if extra:
        s.update(extra)
    return s


def _problems(objects, oids, n_trials, seed, **kw):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_trials):
        pr = make_problem(objects[oids[k % len(oids)]], rng, **kw)
        out.append((pr, ModelIndex(pr.Q, pr.Q_normals)))
    for _, mi in out:  # built once per object in the pipeline: not part of the solver time
        mi.tree, mi.o3d_cloud(with_normals=True)
    return out


def bench_ransac(problems, scenario: str, thr: float, iterations: int) -> list[dict]:
    """RANSAC + final refit (ours and Open3D's) on the same problems."""
    variants = [
        ("ours 1000 it", "ours", SolverParams(ransac_iterations=iterations)),
        ("ours early stop 0.999", "ours", SolverParams(ransac_iterations=iterations, confidence=0.999)),
        ("ours plain (SVD, no sample check)", "ours",
         SolverParams(ransac_iterations=iterations, minimal_solver="svd", sample_check=False)),
        ("open3d 1000 it", "o3d", SolverParams(ransac_iterations=iterations)),
        ("open3d conf 0.999", "o3d", SolverParams(ransac_iterations=iterations, confidence=0.999)),
    ]
    pr0 = problems[0][0]
    for _, kind, p in variants:  # warm-up
        (ransac if kind == "ours" else o3d_ransac)(pr0.T, pr0.T_hat, thr, p)
    out = []
    for name, kind, p in variants:
        rows, raw_rows = [], []
        for i, (pr, _) in enumerate(problems):
            p_i = p.replace(seed=i)
            fn = ransac if kind == "ours" else o3d_ransac
            o, ms, cpu = _timed(lambda: fn(pr.T, pr.T_hat, thr, p_i))
            ok, rot, tr = _ok(o.R, o.t, pr)
            row = {"ok": ok, "rot": rot, "tr": tr, "ms": ms, "cpu_ms": cpu}
            if o.iterations >= 0:  # Open3D does not report its count when it stops early
                row["iterations"] = o.iterations
            rows.append(row)
            if kind == "o3d":
                okr, rotr, trr = _ok(o.info["raw_R"], o.info["raw_t"], pr)
                raw_rows.append({"ok": okr, "rot": rotr, "tr": trr, "ms": ms, "cpu_ms": cpu})
        extra = {}
        if raw_rows:
            extra = {"success_raw_open3d_pose": float(np.mean([r["ok"] for r in raw_rows])),
                     "rot_err_median_raw": float(np.median([r["rot"] for r in raw_rows]))}
        out.append(_summary(name, scenario, rows, extra))
    return out


def _icp_rows(problems, scenario: str, starts, params: dict) -> list[dict]:
    """Ours vs Open3D's ICP from the same start poses ``starts`` ((R0, t0) per problem), for each ICP mode."""
    out = []
    for mode in ("point_to_point", "point_to_plane"):
        p = SolverParams(icp_mode=mode, **params)
        for name, fn in ((f"ours {mode}", icp), (f"open3d {mode}", o3d_icp)):
            fn(problems[0][0].T, problems[0][1], *starts[0], p)  # warm-up
            rows = []
            for (pr, mi), (R0, t0) in zip(problems, starts):
                o, ms, cpu = _timed(lambda: fn(pr.T, mi, R0, t0, p))
                ok, rot, tr = _ok(o.R, o.t, pr)
                row = {"ok": ok, "rot": rot, "tr": tr, "ms": ms, "cpu_ms": cpu}
                if o.iterations >= 0:
                    row["iterations"] = o.iterations
                rows.append(row)
            out.append(_summary(name, scenario, rows))
    return out


def bench_icp(problems, scenario: str, dmax: float, rng) -> list[dict]:
    """ICP alone from the ground truth perturbed by 5-10 deg and 10 mm (about the object centre)."""
    inits = []
    for pr, _ in problems:
        dR = axis_angle_to_R(rng.normal(size=3), np.radians(rng.uniform(5, 10)))
        dt = rng.normal(size=3)
        dt *= 10.0 / np.linalg.norm(dt)
        c = pr.Q.mean(0)
        inits.append(compose(dR, c + dt - dR @ c, pr.R_gt, pr.t_gt))
    return _icp_rows(problems, scenario, inits, {"icp_max_distance": dmax})


def bench_icp_from_ransac(problems, scenario: str) -> list[dict]:
    """ICP alone from our RANSAC result (the pipeline's case): ours vs Open3D, same start poses."""
    inits = [ransac(pr.T, pr.T_hat, 10.0, SolverParams(seed=i)) for i, (pr, _) in enumerate(problems)]
    return _icp_rows(problems, scenario, [(o.R, o.t) for o in inits], {})


def bench_pipeline(problems, scenario: str) -> list[dict]:
    """The whole solver stage through solve_pose (RANSAC + refit + ICP + final evaluation)."""
    variants = [
        ("ours ransac+icp (defaults)", "ransac+icp", SolverParams()),
        ("ours ransac+icp, early stop 0.999", "ransac+icp", SolverParams(confidence=0.999)),
        ("ours ransac (no ICP)", "ransac", SolverParams()),
        ("ours ransac+icp point_to_plane", "ransac+icp", SolverParams(icp_mode="point_to_plane")),
        ("open3d ransac+icp (1000 it)", "o3d-ransac+o3d-icp", SolverParams()),
        ("open3d ransac+icp (conf 0.999)", "o3d-ransac+o3d-icp", SolverParams(confidence=0.999)),
    ]
    out = []
    for name, method, p in variants:
        pr0, mi0 = problems[0]
        solve_pose(pr0.T, pr0.T_hat, mi0, method, params=p)  # warm-up
        rows = []
        for i, (pr, mi) in enumerate(problems):
            p_i = p.replace(seed=i)
            r, ms, cpu = _timed(lambda: solve_pose(pr.T, pr.T_hat, mi, method, params=p_i))
            ok, rot, tr = _ok(r.R, r.t, pr)
            rows.append({"ok": ok, "rot": rot, "tr": tr, "ms": ms, "cpu_ms": cpu})
        out.append(_summary(name, scenario, rows, {"icp_mode": p.icp_mode}))
    return out


def _med(calls) -> tuple[float, float]:
    """Median wall ms and median CPU ms of a list of _timed results."""
    return float(np.median([c[1] for c in calls])), float(np.median([c[2] for c in calls]))


def bench_scaling(objects, oids, reps: int, o3d_reps: int, ns, its) -> dict:
    """Time vs N (1000 iterations) and vs iterations (N = 1024), 50 % outliers: wall and CPU ms."""
    res = {"n": [], "iterations": []}
    for n in ns:
        probs = _problems(objects, oids, reps, 100 + n, n=n, outlier_frac=0.5)
        ransac(probs[0][0].T, probs[0][0].T_hat, 10.0)
        ours = _med([_timed(lambda: ransac(pr.T, pr.T_hat, 10.0)) for pr, _ in probs])
        o3d = _med([_timed(lambda: o3d_ransac(pr.T, pr.T_hat, 10.0)) for pr, _ in probs[:o3d_reps]])
        res["n"].append({"N": n, "ours_ms": ours[0], "ours_cpu_ms": ours[1], "open3d_ms": o3d[0],
                         "open3d_cpu_ms": o3d[1]})
    probs = _problems(objects, oids, reps, 7, n=1024, outlier_frac=0.5)
    for h in its:
        p = SolverParams(ransac_iterations=h)
        ransac(probs[0][0].T, probs[0][0].T_hat, 10.0, p)
        ours = _med([_timed(lambda: ransac(pr.T, pr.T_hat, 10.0, p)) for pr, _ in probs])
        o3d = _med([_timed(lambda: o3d_ransac(pr.T, pr.T_hat, 10.0, p)) for pr, _ in probs[:o3d_reps]])
        res["iterations"].append({"iterations": h, "ours_ms": ours[0], "ours_cpu_ms": ours[1], "open3d_ms": o3d[0],
                                  "open3d_cpu_ms": o3d[1]})
    return res


def bench_batched(objects, oids, sizes, reps: int) -> list[dict]:
    """Several objects per image: one padded RANSAC batch vs one call per object (ms per object)."""
    out = []
    for B in sizes:
        rng_seed = 200 + B
        probs = _problems(objects, oids, B, rng_seed, n=1024, outlier_frac=0.5)
        pairs = [(pr.T, pr.T_hat) for pr, _ in probs]
        ransac_batch(pairs, 10.0)
        tb = _med([_timed(lambda: ransac_batch(pairs, 10.0)) for _ in range(reps)])
        ts = _med([_timed(lambda: [ransac(a, b, 10.0) for a, b in pairs]) for _ in range(reps)])
        same = all(np.allclose(x.R, y.R, atol=1e-9) for x, y in zip(ransac_batch(pairs, 10.0),
                                                                     [ransac(a, b, 10.0) for a, b in pairs]))
        out.append({"objects": B, "batched_ms_per_object": tb[0] / B, "batched_cpu_ms_per_object": tb[1] / B,
                    "sequential_ms_per_object": ts[0] / B, "sequential_cpu_ms_per_object": ts[1] / B,
                    "identical_results": bool(same)})
    return out


def bench_fpfh(objects, oids, n_trials: int, seed: int) -> list[dict]:
    """The classic baseline without the flow model: FPFH + feature RANSAC + ICP on the full partial view."""
    rng = np.random.default_rng(seed)
    probs = []
    for k in range(n_trials):
        pr = make_problem(objects[oids[k % len(oids)]], rng, n=4096, outlier_frac=0.0)
        probs.append((pr, ModelIndex(pr.Q, pr.Q_normals)))
    out = []
    for mutual in (False, True):
        rows = []
        for i, (pr, mi) in enumerate(probs):
            r, ms, cpu = _timed(lambda: fpfh_ransac_icp(pr.T, mi, pr.diameter, mutual_filter=mutual, icp="ours",
                                                        params=SolverParams(), seed=i))
            ok, rot, tr = _ok(r.R, r.t, pr)
            rows.append({"ok": ok, "rot": rot, "tr": tr, "ms": ms, "cpu_ms": cpu})
        out.append(_summary(f"fpfh + feature RANSAC + ICP (mutual_filter={mutual})", "partial view, N=4096", rows))
    return out


def _table(rows: list[dict], cols: list[tuple[str, str, str]]) -> str:
    head = "| " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "|".join("---" for _ in cols) + "|"
    body = []
    for r in rows:
        body.append("| " + " | ".join(format(r[c[0]], c[2]) if c[0] in r and c[2] else str(r.get(c[0], ""))
                                      for c in cols) + " |")
    return "\n".join([head, sep, *body])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--objects", default="1,6,7", help="built-in object ids (asymmetric shapes)")
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="a few trials, small scaling sweep (smoke test)")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: ransac,icp,pipeline,scaling,"
                                                "batched,fpfh")
    ap.add_argument("--out", default=None, help="JSON file for the results")
    args = ap.parse_args()
    skip = set(s for s in args.skip.split(",") if s)
    trials = 5 if args.quick else args.trials
    oids = [int(x) for x in args.objects.split(",")]
    objects = {m.obj_id: m for m, _ in builtin_objects()}
    import open3d as o3d

    load0 = os.getloadavg()
    meta = {"cpus": os.cpu_count(), "load_average_start": load0, "platform": platform.platform(),
            "torch": torch.__version__, "torch_threads_default": torch.get_num_threads(), "open3d": o3d.__version__,
            "trials": trials, "objects": oids, "success": f"rot < {ROT_OK} deg and t < {TR_OK} mm"}
    print(f"pose-solver benchmark: {os.cpu_count()} CPUs, load average {load0[0]:.2f} {load0[1]:.2f} "
          f"{load0[2]:.2f}, torch {torch.__version__}, open3d {o3d.__version__}, {trials} trials, objects {oids}")
    results: dict = {"meta": meta}
    t_all = time.perf_counter()
    scenarios = [("20% outliers", dict(outlier_frac=0.2)), ("50% outliers", dict(outlier_frac=0.5)),
                 ("80% outliers", dict(outlier_frac=0.8)), ("fig5 errors", dict(outliers="fig5"))]
    probs = {name: _problems(objects, oids, trials, 1 + k, n=1024, **kw) for k, (name, kw) in enumerate(scenarios)}
    cols = [("scenario", "scenario", ""), ("method", "method", ""), ("success", "success", ".0%"),
            ("ms_median", "ms median", ".1f"), ("ms_p90", "ms p90", ".1f"), ("cpu_ms_median", "CPU ms", ".1f"),
            ("iterations_median", "iterations", ".0f"), ("rot_err_median", "rot err deg", ".3f"),
            ("tr_err_median", "t err mm", ".3f")]
    if "ransac" not in skip:
        rows = []
        for name, _ in scenarios:
            rows += bench_ransac(probs[name], name, 10.0, args.iterations)
            print(f"  ransac {name} done ({time.perf_counter() - t_all:.0f} s)", flush=True)
        results["ransac"] = rows
        print("\nRANSAC + final refit (N=1024, 10 mm):")
        print(_table(rows, cols + [("success_raw_open3d_pose", "success of Open3D's raw pose", ".0%")]))
    if "icp" not in skip:
        rows = bench_icp_from_ransac(probs["50% outliers"], "from our RANSAC, 50% outliers")
        rows += bench_icp(probs["50% outliers"], "GT + 5-10 deg / 10 mm", 10.0, np.random.default_rng(5))
        results["icp"] = rows
        print("\nICP alone (N=1024 vs M=8192, 10 mm, up to 3000 it), from our RANSAC pose and from a perturbed GT:")
        print(_table(rows, cols))
    if "pipeline" not in skip:
        rows = []
        probs["fig5, all 7 objects"] = _problems(objects, sorted(objects), trials, 11, n=1024, outliers="fig5")
        for name in [n for n, _ in scenarios] + ["fig5, all 7 objects"]:
            rows += bench_pipeline(probs[name], name)
            print(f"  pipeline {name} done ({time.perf_counter() - t_all:.0f} s)", flush=True)
        results["pipeline"] = rows
        print("\nWhole solver stage, solve_pose (RANSAC + refit + ICP + evaluation):")
        print(_table(rows, cols[:-3] + cols[-2:]))
    if "scaling" not in skip:
        ns = (256, 1024, 4096) if args.quick else (256, 512, 1024, 2048, 4096)
        its = (100, 1000) if args.quick else (100, 250, 500, 1000, 2000, 4000)
        sc = bench_scaling(objects, oids, 3 if args.quick else 15, 2 if args.quick else 3, ns, its)
        results["scaling"] = sc
        print("\nRANSAC time vs N (1000 iterations, 50 % outliers):")
        sc_cols = [("ours_ms", "ours ms", ".1f"), ("ours_cpu_ms", "ours CPU ms", ".1f"),
                   ("open3d_ms", "open3d ms", ".1f"), ("open3d_cpu_ms", "open3d CPU ms", ".1f")]
        print(_table(sc["n"], [("N", "N", "d")] + sc_cols))
        print("\nRANSAC time vs iterations (N = 1024):")
        print(_table(sc["iterations"], [("iterations", "iterations", "d")] + sc_cols))
    if "batched" not in skip:
        rows = bench_batched(objects, oids, (1, 4, 8, 16), 3 if args.quick else 10)
        results["batched"] = rows
        print("\nSeveral objects per image (N = 1024 each, 1000 iterations):")
        print(_table(rows, [("objects", "objects", "d"), ("batched_ms_per_object", "batched ms/object", ".2f"),
                            ("batched_cpu_ms_per_object", "batched CPU ms/object", ".2f"),
                            ("sequential_ms_per_object", "one call per object ms", ".2f"),
                            ("sequential_cpu_ms_per_object", "one call per object CPU ms", ".2f"),
                            ("identical_results", "identical", "")]))
    if "fpfh" not in skip:
        rows = bench_fpfh(objects, oids, max(3, trials // 2), 99)
        results["fpfh"] = rows
        print("\nClassic baseline without correspondences (Open3D FPFH, voxel 5 % of the diameter):")
        print(_table(rows, cols[1:4] + cols[5:6] + cols[-2:]))
    meta["load_average_end"] = os.getloadavg()
    meta["seconds"] = time.perf_counter() - t_all
    print(f"\nload average at the end {meta['load_average_end'][0]:.2f}; {meta['seconds']:.0f} s")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
