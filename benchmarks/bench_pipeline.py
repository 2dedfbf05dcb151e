"""Baselines and ablations of the pose pipeline (paper Fig. 4b/4c/5 and the classic baseline), one JSON + PNG plots.

    python benchmarks/bench_pipeline.py [--checkpoint RUN] [--dataset DIR] [--out bench_out] \
        [--steps 1,2,5,10,20,50] [--k-images 6] [--real ../shared/data/real]

On the synthetic test split (generated when --dataset is absent: built-in objects, seed 1000, the demo's split)
and the real LM-O / TYO-L images, with GT visible masks:

* Flose at the default K = 10 with each solver: svd, svd+icp, ransac, ransac+icp (the flow runs once; every
  solver gets the same T, T_hat);
* Euler steps K (AR and seconds per object by stage) on the first ``--k-images`` images;
* inlier ratio of T_hat vs the GT T^r at tau = 0.5/1/2/3/5/10 % of the diameter;
* classic baseline: Open3D FPFH + RANSAC + ICP on the same T and Q (``fpfh+icp``);
* oracle flow: T_hat = GT T^r with 30 % outliers, then RANSAC + ICP (what the rest of the pipeline allows);
* ``--hypotheses H`` flow samples per object, the pose with the best ICP fitness kept.

Feature ablations (overlap only / appearance only / geometry-only RPF-style) need models trained with
``--no-appearance`` / ``--no-overlap``: pass them with ``--ablation NAME=RUN_DIR`` (repeatable).
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from flose.io.bop import BopDataset, write_results_csv
from flose.types import Estimate
from flose.eval.evaluate import evaluate_results
from flose.inference.estimator import OracleFlowEstimator, PoseEstimator
from flose.inference.runners import _image_requests
from flose.registration import solve_pose_batch

TAUS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.10)
SOLVERS = ("svd", "svd+icp", "ransac", "ransac+icp")


def collect(est: PoseEstimator, ds: BopDataset, split="test", max_images=None):
    """Run the estimator image by image: list of (request, estimate, image_seconds)."""
    by_image = defaultdict(list)
    for tg in ds.targets(split):
        by_image[(tg.scene_id, tg.im_id)].append(tg)
    images = sorted(by_image)[: max_images or None]
    for o in sorted({tg.obj_id for k in images for tg in by_image[k]}):
        est.prepare_object(ds.model(o), ds.models_info[o].diameter)
    out = []
    for sc, im in images:
        _, reqs = _image_requests(ds, split, sc, im, by_image[(sc, im)], "gt", None)
        t0 = time.perf_counter()
        ests = est.estimate(reqs)
        dt = time.perf_counter() - t0
        out += [(r, e, dt) for r, e in zip(reqs, ests)]
    return out


def score(ds_root, rows, path, split="test", subset: bool = False) -> dict:
    """rows: (key (sc, im, obj, gt), R, t, score, image_seconds) -> BOP scores. subset: score only the targets
    of the images that have rows (a run on the first images of a split), else all targets of the split."""
    write_results_csv(path, [Estimate(k[0], k[1], k[2], float(s), R, t, float(dt)) for k, R, t, s, dt in rows])
    images = {(k[0], k[1]) for k, *_ in rows} if subset else None
    sc = evaluate_results(ds_root, split, path, progress=False, images=images)
    return {k: sc[k] for k in ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
                               "bop19_average_recall_mspd")}


def gt_lookup(ds, split="test"):
    return {(sc, im, g.obj_id, g.gt_id): (g.R, g.t) for sc in ds.scene_ids(split)
            for im, gts in ds.scene_gt(split, sc).items() for g in gts}


def inlier_ratios(items, gt) -> dict:
    """Fraction of T_hat rows within tau x diameter of the GT T^r (paper Fig. 5)."""
    hits = {t: [] for t in TAUS}
    for r, e, _ in items:
        if len(e.T_mm) == 0:
            continue
        R, t = gt[r.key]
        tr = (e.T_mm - t) @ R
        d = np.linalg.norm(e.T_hat_mm - tr, axis=1) / r.diameter
        for tau in TAUS:
            hits[tau].append(float((d < tau).mean()))
    return {f"{100 * t:g}%": float(np.mean(v)) if v else None for t, v in hits.items()}


def resolve(est: PoseEstimator, items, method):
    """Re-solve stored (T, T_hat) with another solver; returns rows for :func:`score` and seconds per object."""
    ok = [(r, e, dt) for r, e, dt in items if len(e.T_mm)]
    models = [est.prepare_object(r.model, r.diameter).index for r, _, _ in ok]  # cached per mesh
    t0 = time.perf_counter()
    sols = solve_pose_batch([(e.T_mm, e.T_hat_mm, m) for (_, e, _), m in zip(ok, models)], method, params=est.params,
                            diameters=[r.diameter for r, _, _ in ok])
    sec = (time.perf_counter() - t0) / max(1, len(ok))
    rows = []
    for (r, e, dt), s in zip(ok, sols):
        R, t = s.model_to_camera()
        rows.append((r.key, R, t, s.inlier_ratio if s.ok else 0.0, dt - e.times.get("solver", 0) + sec))
    return rows, sec


def run_split(name, ds_root, a, est_args, out, report):
    ds = BopDataset(ds_root)
    gt = gt_lookup(ds)
    res = {}
    est = PoseEstimator(a.checkpoint, steps=10, **est_args)
    items = collect(est, ds)
    res["n_objects"] = len(items)
    res["flose_default"] = {**score(ds_root, [(r.key, e.R, e.t, e.score, dt) for r, e, dt in items], out / f"{name}_flose.csv"),
                            "seconds_per_object": {k: float(np.mean([e.times.get(k, 0) for _, e, _ in items]))
                                                   for k in ("lift", "appearance", "encoder", "flow", "solver", "total")}}
    res["inlier_ratio_K10"] = inlier_ratios(items, gt)
    res["solvers"] = {}
    for m in SOLVERS + ("fpfh+icp",):
        rows, sec = resolve(est, items, m)
        res["solvers"][m] = {**score(ds_root, rows, out / f"{name}_{m.replace('+', '_')}.csv"), "solver_seconds_per_object": sec}
        print(name, m, res["solvers"][m], flush=True)
    # oracle flow
    ora = OracleFlowEstimator(a.checkpoint, steps=1, gt=gt, **est_args)
    oi = collect(ora, ds)
    res["oracle_flow"] = score(ds_root, [(r.key, e.R, e.t, e.score, dt) for r, e, dt in oi], out / f"{name}_oracle.csv")
    # Euler steps
    res["euler_steps"] = {}
    for K in [int(k) for k in a.steps.split(",")]:
        e2 = PoseEstimator(a.checkpoint, steps=K, **est_args)
        it = collect(e2, ds, max_images=a.k_images)
        res["euler_steps"][K] = {**score(ds_root, [(r.key, e.R, e.t, e.score, dt) for r, e, dt in it], out / f"{name}_K{K}.csv",
                                       subset=a.k_images is not None),
                                 "n_objects": len(it), "inlier_ratio": inlier_ratios(it, gt),
                                 "seconds_per_object": {k: float(np.mean([e.times.get(k, 0) for _, e, _ in it]))
                                                        for k in ("encoder", "flow", "solver", "total")}}
        print(name, "K", K, res["euler_steps"][K], flush=True)
    # several flow samples per object, the best ICP fitness wins
    if a.hypotheses > 1:
        e4 = PoseEstimator(a.checkpoint, steps=10, hypotheses=a.hypotheses, **est_args)
        it = collect(e4, ds)
        res["hypotheses"] = {a.hypotheses: {**score(ds_root, [(r.key, e.R, e.t, e.score, dt) for r, e, dt in it],
                                                    out / f"{name}_H{a.hypotheses}.csv"),
                                            "seconds_per_object": float(np.mean([e.times.get("total", 0) for _, e, _ in it]))}}
        print(name, "hypotheses", res["hypotheses"], flush=True)
    for abl in a.ablation:
        nm, run = abl.split("=", 1)
        e3 = PoseEstimator(run, steps=10, **est_args)
        it = collect(e3, ds)
        res.setdefault("features", {})[nm] = score(ds_root, [(r.key, e.R, e.t, e.score, dt) for r, e, dt in it], out / f"{name}_{nm}.csv")
    report[name] = res
    return res


def plots(report, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(14, 4))
    for name, res in report.items():
        if not isinstance(res, dict) or "euler_steps" not in res:
            continue
        Ks = sorted(int(k) for k in res["euler_steps"])
        axs[0].plot(Ks, [res["euler_steps"][k]["bop19_average_recall"] for k in Ks], "o-", label=name)
        axs[0].set_xscale("log")
        axs[0].set_xlabel("Euler steps K")
        axs[0].set_ylabel("AR")
        sv = list(res["solvers"])
        axs[1].bar([f"{name}\n{s}" for s in sv], [res["solvers"][s]["bop19_average_recall"] for s in sv])
        axs[1].tick_params(axis="x", rotation=60, labelsize=6)
        axs[1].set_ylabel("AR")
        ir = res["inlier_ratio_K10"]
        axs[2].plot(list(ir), [v or 0 for v in ir.values()], "o-", label=name)
        axs[2].set_xlabel("tau (fraction of the diameter)")
        axs[2].set_ylabel("inlier ratio of T_hat")
    axs[0].legend()
    axs[2].legend()
    fig.tight_layout()
    fig.savefig(out / "bench_pipeline.png", dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--steps", default="1,2,5,10,20,50")
    ap.add_argument("--k-images", type=int, default=6)
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--ablation", action="append", default=[])
    ap.add_argument("--hypotheses", type=int, default=4, help="also run with this many flow samples per object (1: skip)")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    ds_root = a.dataset
    if ds_root is None:
        from flose.synth import generate_dataset

        ds_root = a.out / "synth"
        if not (ds_root / "test").is_dir():
            generate_dataset(ds_root, scenes=3, images_per_scene=5, seed=1000, splits=("test",), overwrite=True)
    report = {"checkpoint": str(a.checkpoint or "packaged default")}
    run_split("synthetic", ds_root, a, {}, a.out, report)
    for nm in ("lmo", "tyol"):
        d = a.real / nm
        if (d / "test").is_dir():
            run_split(nm, d, argparse.Namespace(**{**vars(a), "k_images": None}), {}, a.out, report)
        else:
            print(f"skipping real {nm}: {d / 'test'} not found (run from the repo root or pass --real)", flush=True)
    (a.out / "bench_pipeline.json").write_text(json.dumps(report, indent=1))
    plots(report, a.out)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
