"""Baselines and ablations of the pose pipeline (paper Fig. 4b/4c/5 and the classic baseline), one JSON + PNG plots.

    python -m benchmarks.bench_pipeline [--checkpoint RUN] [--dataset DIR] [--out bench_out] \
        [--steps 1,2,5,10,20,50] [--k-images 6] [--real ../shared/data/real] [--sets synthetic,lmo,tyol]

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
import itertools
import json
import time

import numpy as np

from benchmarks.common import (base_parser, collect, gt_lookup, inference_config, make_estimator, real_sets, rows_of,
                               score, stage_seconds, synthetic_split)
from flose.inference.estimator import PoseEstimator
from flose.io.bop import BopDataset
from flose.registration import solve_pose_batch

TAUS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.10)
SOLVERS = ("svd", "svd+icp", "ransac", "ransac+icp")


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
    sols = solve_pose_batch([(e.T_mm, e.T_hat_mm, m) for (_, e, _), m in zip(ok, models)], method,
                            params=est.config.solver_params,
                            diameters=[r.diameter for r, _, _ in ok])
    sec = (time.perf_counter() - t0) / max(1, len(ok))
    rows = []
    for (r, e, dt), s in zip(ok, sols):
        R, t = s.model_to_camera()
        rows.append((r.key, R, t, s.inlier_ratio if s.ok else 0.0, dt - e.times.get("solver", 0) + sec))
    return rows, sec


def run_split(name, ds_root, a, out, report):
    """Every study on one split; each estimator is the paper's inference (K = 10, one sample, fitness) with the
    study's field replaced."""
    ds = BopDataset(ds_root)
    gt = gt_lookup(ds)
    res = {}
    paper = inference_config("paper", threads=a.threads, seed=a.seed)
    est = make_estimator(a.checkpoint, paper)
    items = collect(est, ds)
    res["n_objects"] = len(items)
    res["flose_default"] = {**score(ds_root, rows_of(items), out / f"{name}_flose.csv"),
                            "seconds_per_object": stage_seconds(items, ("lift", "appearance", "encoder", "flow", "solver",
                                                                        "total"))}
    res["inlier_ratio_K10"] = inlier_ratios(items, gt)
    res["solvers"] = {}
    for m in SOLVERS + ("fpfh+icp",):
        rows, sec = resolve(est, items, m)
        res["solvers"][m] = {**score(ds_root, rows, out / f"{name}_{m.replace('+', '_')}.csv"), "solver_seconds_per_object": sec}
        print(name, m, res["solvers"][m], flush=True)
    # oracle flow: the ground truth with 30 % outliers (what the rest of the pipeline allows)
    oi = collect(make_estimator(a.checkpoint, paper.replace(steps=1), proposals="oracle", gt=gt), ds)
    res["oracle_flow"] = score(ds_root, rows_of(oi), out / f"{name}_oracle.csv")
    # Euler steps
    res["euler_steps"] = {}
    for K in [int(k) for k in a.steps.split(",")]:
        it = collect(make_estimator(a.checkpoint, paper.replace(steps=K)), ds, max_images=a.k_images)
        res["euler_steps"][K] = {**score(ds_root, rows_of(it), out / f"{name}_K{K}.csv", subset=a.k_images is not None),
                                 "n_objects": len(it), "inlier_ratio": inlier_ratios(it, gt),
                                 "seconds_per_object": stage_seconds(it, ("encoder", "flow", "solver", "total"))}
        print(name, "K", K, res["euler_steps"][K], flush=True)
    # several flow samples per object, the best ICP fitness wins
    if a.hypotheses > 1:
        it = collect(make_estimator(a.checkpoint, paper.replace(hypotheses=a.hypotheses)), ds)
        res["hypotheses"] = {a.hypotheses: {**score(ds_root, rows_of(it), out / f"{name}_H{a.hypotheses}.csv"),
                                            "seconds_per_object": stage_seconds(it, ("total",))["total"]}}
        print(name, "hypotheses", res["hypotheses"], flush=True)
    for abl in a.ablation:
        nm, run = abl.split("=", 1)
        it = collect(make_estimator(run, paper), ds)
        res.setdefault("features", {})[nm] = score(ds_root, rows_of(it), out / f"{name}_{nm}.csv")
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


ORDERINGS = {  # the paper's claims (Fig. 4b, 4c): each list from best to worst
    "solvers": ["ransac+icp", "svd+icp", "ransac", "svd"],
}


def _holds(values: dict, order: list) -> list[dict]:
    """For each adjacent pair of ``order``: the means, and whether the better one's worst seed beats the worse one's
    best seed ("beyond the spread")."""
    out = []
    for hi, lo in itertools.pairwise(order):
        a, b = values[hi], values[lo]
        out.append({"better": hi, "worse": lo, "mean_better": float(np.mean(a)), "mean_worse": float(np.mean(b)),
                    "holds_on_mean": bool(np.mean(a) > np.mean(b)), "holds_beyond_spread": bool(min(a) > max(b))})
    return out


def multi_seed(a, seeds: list[int]) -> None:
    """Every study once per estimator seed; per set the AR of each seed, mean, spread and the orderings."""
    import torch

    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    sets = a.sets.split(",")
    splits = ([("synthetic", synthetic_split(a.out, a.dataset))] if "synthetic" in sets else []) + \
        real_sets(a.real, [s for s in ("lmo", "tyol") if s in sets])
    report = {"checkpoint": str(a.checkpoint or "packaged default"), "seeds": seeds, "per_seed": {}, "summary": {}}
    for s in seeds:
        per = {}
        for nm, root in splits:
            sub = argparse.Namespace(**{**vars(a), "seed": s, "k_images": a.k_images if nm == "synthetic" else None})
            run_split(nm, root, sub, a.out / f"seed{s}", per)
        report["per_seed"][s] = per
        (a.out / "bench_pipeline_seeds.json").write_text(json.dumps(report, indent=1))
    for nm, _ in splits:
        runs = [report["per_seed"][s][nm] for s in seeds]
        solv = {m: [r["solvers"][m]["bop19_average_recall"] for r in runs] for m in runs[0]["solvers"]}
        ks = sorted(int(k) for k in runs[0]["euler_steps"])
        steps = {k: [r["euler_steps"][k]["bop19_average_recall"] for r in runs] for k in ks}
        report["summary"][nm] = {
            "solvers": {m: {"ar": v, "mean": float(np.mean(v)), "spread": float(np.ptp(v))} for m, v in solv.items()},
            "euler_steps": {k: {"ar": v, "mean": float(np.mean(v)), "spread": float(np.ptp(v))} for k, v in steps.items()},
            "orderings": {"solvers": _holds(solv, ORDERINGS["solvers"]),
                          "ar_rises_with_K": _holds({k: steps[k] for k in ks[::-1]}, ks[::-1])}}
        print(nm, json.dumps(report["summary"][nm]["orderings"], indent=1), flush=True)
    (a.out / "bench_pipeline_seeds.json").write_text(json.dumps(report, indent=1))


def main():
    ap = base_parser(__doc__.splitlines()[0])
    ap.add_argument("--steps", default="1,2,5,10,20,50", help="comma list of Euler steps K for the steps study")
    ap.add_argument("--k-images", type=int, default=6, help="the steps study on the first images of the synthetic split")
    ap.add_argument("--ablation", action="append", default=[], help="NAME=RUN_DIR: a feature ablation (repeatable)")
    ap.add_argument("--hypotheses", type=int, default=4, help="also run with this many flow samples per object (1: skip)")
    ap.add_argument("--sets", default="synthetic,lmo,tyol", help="which test sets to run")
    ap.add_argument("--seeds", default="0", help="comma list of estimator seeds (flow noise, RANSAC); with several, "
                    "every study runs once per seed and the JSON's `orderings` says which orderings hold beyond the "
                    "seed spread")
    a = ap.parse_args()
    seeds = [int(x) for x in a.seeds.split(",")]
    a.seed = seeds[0]
    if len(seeds) > 1:
        return multi_seed(a, seeds)
    import torch

    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    sets = a.sets.split(",")
    report = {"checkpoint": str(a.checkpoint or "packaged default")}
    if "synthetic" in sets:
        run_split("synthetic", synthetic_split(a.out, a.dataset), a, a.out, report)
    for nm, root in real_sets(a.real, [s for s in ("lmo", "tyol") if s in sets]):
        run_split(nm, root, argparse.Namespace(**{**vars(a), "k_images": None}), a.out, report)
    (a.out / "bench_pipeline.json").write_text(json.dumps(report, indent=1))
    plots(report, a.out)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
