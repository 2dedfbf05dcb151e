"""Several flow samples per object, and how to pick one: ICP fitness (the paper's criterion) vs depth verification.

    python -m benchmarks.bench_hypotheses [--checkpoint RUN] [--preset paper] [--hypotheses 1,4,8] [--steps 2,10] \
        [--proposals flow,null] [--out bench_out]

On the demo's synthetic test split (built-in objects, seed 1000; generated into ``OUT/synth`` if absent) and the
real LM-O / TYO-L images (GT visible masks). Every run is ``InferenceConfig.preset(--preset)`` (default ``paper``)
with the fields given on the command line replaced; the comma-list flags (``--steps``, ``--hypotheses``,
``--refine``, ``--flips``) sweep, a flag left out keeps the preset's value. For each K in ``--steps`` and H in
``--hypotheses``: BOP AR for each selection of ``--selects`` (``fitness``, ``depth``, ``depth+appearance``:
:mod:`flose.inference.selection`), seconds per object by stage, and ``best-of-H``: the hypothesis closest to the
ground truth by MSSD (how much a better verifier could gain; not an exact AR ceiling, since AR also scores VSD and
MSPD). ``--proposals flow,null,oracle``: where T_hat comes from (``flow``: the model; ``null``: T turned by a
uniformly random rotation about its centroid, ``tests.helpers.oracles.NullProposer``; ``oracle``: the ground truth
with ``--oracle-outliers`` of its rows moved at random); with ``flow`` and ``null`` both, the report's
``margin_over_null`` is the flow's AR minus the null's at each setting: what the flow learned.
``--seed-sweep N``: on the real images (one object each), the largest K, H again with seeds 0..N-1 (MSSD /
diameter per seed). ``--refine R[,R2]`` (``--flips 0,1``): the R best hypotheses (and their 180-degree turns)
refined on the dense target cloud and chosen again. Results: ``OUT/bench_hypotheses_SETS.json`` and ``.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from benchmarks.common import (ORACLE_OUTLIERS, PROPOSALS, REAL_SETS, BestOfH, base_parser, collect, gt_lookup,
                               inference_config, make_estimator, mssd_over_diameter, real_sets, rows_of, score,
                               stage_seconds, symmetries, synthetic_split)
from flose.io.bop import BopDataset


def _ints(s: str | None) -> list:
    return [None] if s is None else [int(x) for x in s.split(",")]


def _configs(a):
    """(label, InferenceConfig, selection) of every run of the sweep."""
    base = inference_config(a.preset, points=a.points, draws=a.draws, solver=a.solver, seed=a.seed, threads=a.threads)
    for K in _ints(a.steps):
        for H in _ints(a.hypotheses):
            for R in _ints(a.refine):
                cfg = base.replace(**{k: v for k, v in (("steps", K), ("hypotheses", H), ("refine", R)) if v is not None})
                flips = [bool(x) for x in _ints(a.flips)] if a.flips is not None else [cfg.flips]
                for fl in (flips if cfg.refine else [cfg.flips]):
                    c = cfg.replace(flips=fl)
                    for sel in (("fitness",) if c.hypotheses == 1 and not c.refine else a.selects.split(",")):
                        label = (f"K={c.steps} H={c.hypotheses} " + (f"N={c.points} " if c.points else "")
                                 + ("per-hypothesis-draws " if c.draws != "shared" else "")
                                 + (f"refine={c.refine}{'' if c.flips else ' no-flips'} " if c.refine else "")
                                 + (f"seed={c.seed} " if c.seed else "")
                                 + (f"solver={c.solver} " if c.solver != "ransac+icp" else "") + sel)
                        yield label, c, sel


def _estimator(a, cfg, sel, proposals, gt, syms):
    est = make_estimator(a.checkpoint, cfg.replace(select="depth" if sel == "best-of-H" else sel),
                         proposals=proposals, gt=gt, outliers=a.oracle_outliers)
    if sel == "best-of-H":
        est.selector = BestOfH(gt, syms)
    return est


def run(name, ds_root, a, out, report):
    ds = BopDataset(ds_root)
    gt, syms = gt_lookup(ds), symmetries(ds)
    res = {}
    for proposals in a.proposals.split(","):
        for label, cfg, sel in _configs(a):
            key = label + ("" if proposals == "flow" else f" proposals={proposals}")
            est = _estimator(a, cfg, sel, proposals, gt, syms)
            t0 = time.perf_counter()
            items = collect(est, ds, max_images=a.max_images)
            wall = time.perf_counter() - t0
            res[key] = {**score(ds_root, rows_of(items), out / f"{name}_{key.replace(' ', '_')}.csv",
                                subset=a.max_images is not None),
                        "seconds_per_object": stage_seconds(items), "wall_seconds": wall, "n_objects": len(items),
                        "failed": sum(not e.ok for _, e, _ in items),
                        "low_confidence": sum(e.status == "low_confidence" for _, e, _ in items),
                        "proposals": proposals, "inference_config": cfg.to_dict()}
            print(name, key, {k: v for k, v in res[key].items() if k != "inference_config"}, flush=True)
    report[name] = res
    margins = {k: v["bop19_average_recall"] - res[f"{k} proposals=null"]["bop19_average_recall"]
               for k, v in res.items() if v["proposals"] == "flow" and f"{k} proposals=null" in res}
    if margins:
        report[name + "_margin_over_null"] = margins
        print(name, "flow AR minus null AR", {k: round(v, 4) for k, v in margins.items()}, flush=True)


def seed_sweep(name, ds_root, a, report):
    """Real images are single objects: repeat the last K, H, refine and flips of the sweep with seeds 0..n-1 and
    report MSSD / diameter."""
    ds = BopDataset(ds_root)
    gt, syms = gt_lookup(ds), symmetries(ds)
    label, cfg, _ = list(_configs(a))[-1]
    setting = " ".join(p for p in label.split()[:-1] if not p.startswith("seed="))
    out = {}
    for proposals in a.proposals.split(","):
        for sel in [x for x in a.selects.split(",") if x != "best-of-H"]:
            errs = []
            for seed in range(a.seed_sweep):
                est = _estimator(a, cfg.replace(seed=seed), sel, proposals, gt, syms)
                errs += [mssd_over_diameter(r, e.R, e.t, gt, syms) for r, e, _ in collect(est, ds)]
            key = f"{setting} {sel}" + ("" if proposals == "flow" else f" proposals={proposals}")
            out[key] = {"mssd_over_diameter_per_seed": errs}
            print(name, "seeds", key, [round(x, 3) for x in errs], flush=True)
    report.setdefault(name + "_seeds", {}).update(out)


def plot(report: dict, path: Path) -> None:
    """AR vs seconds per object, one line per (set, selection), one point per H."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, res in report.items():
        if not isinstance(res, dict) or name.endswith(("_seeds", "_margin_over_null")):
            continue
        lines = {}  # one line per setting without H (K, N, refine, selection); one point per H
        for k, v in res.items():
            parts = k.split()
            h = int(parts[1][2:])
            label = " ".join(p for p in parts if not p.startswith("H="))
            if h == 1 and label.endswith("fitness") and "refine" not in label:
                label = label[: -len("fitness")]  # the single sample starts every selection's line
                for other in {" ".join(p for p in q.split() if not p.startswith("H=")) for q in res}:
                    if other.startswith(label) and other != label + "fitness":
                        lines.setdefault(other, []).append((h, v["seconds_per_object"]["total"], v["bop19_average_recall"]))
                label += "fitness"
            lines.setdefault(label, []).append((h, v["seconds_per_object"]["total"], v["bop19_average_recall"]))
        for label, pts in lines.items():
            pts.sort()
            ax.plot([p[1] for p in pts], [p[2] for p in pts], "o-", label=f"{name} {label}")
            for h, x, y in pts:
                ax.annotate(f"H={h}", (x, y), fontsize=7)
    ax.set_xlabel("seconds per object")
    ax.set_ylabel("BOP AR")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = base_parser(__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper", help="inference preset whose fields the flags below replace "
                    "(accurate, paper, fast; default paper)")
    ap.add_argument("--steps", default=None, help="comma list of Euler steps K (default: the preset's)")
    ap.add_argument("--hypotheses", default=None, help="comma list of flow samples H per object (default: the preset's)")
    ap.add_argument("--points", type=int, default=None, help="points per flow sample (default: the preset's)")
    ap.add_argument("--draws", default=None, help="shared | per-hypothesis (each hypothesis its own point subsample)")
    ap.add_argument("--selects", default="fitness,depth,best-of-H", help="selections to run for H > 1 or with --refine")
    ap.add_argument("--solver", default=None, help="pose solver of every run (svd, svd+icp, ransac, ransac+icp, ...)")
    ap.add_argument("--seed", type=int, default=None, help="estimator seed (flow noise, point subsets) of the runs")
    ap.add_argument("--refine", default=None, help="comma list: best hypotheses refined on the dense cloud (0 = off)")
    ap.add_argument("--flips", default=None, help="comma list of 0/1: with --refine, also the 180-degree turns")
    ap.add_argument("--proposals", default="flow", help=f"comma list of where T_hat comes from: {', '.join(PROPOSALS)} "
                    "(default flow; flow,null also reports the flow's margin over the null)")
    ap.add_argument("--oracle-outliers", type=float, default=ORACLE_OUTLIERS,
                    help="--proposals oracle: fraction of rows moved to random places")
    ap.add_argument("--seed-sweep", type=int, default=0, help="real sets: repeat the largest K, H with this many seeds")
    ap.add_argument("--max-images", type=int, default=None, help="first images of each set only (quick runs)")
    ap.add_argument("--sets", default="synthetic,lmo,tyol", help="which test sets to run")
    a = ap.parse_args()
    bad = [p for p in a.proposals.split(",") if p not in PROPOSALS]
    if bad:
        ap.error(f"unknown --proposals {bad}: use {', '.join(PROPOSALS)}")
    a.out.mkdir(parents=True, exist_ok=True)
    sets = a.sets.split(",")
    base = inference_config(a.preset, points=a.points, draws=a.draws, solver=a.solver, seed=a.seed)
    report = {"checkpoint": a.checkpoint or "packaged default", "preset": a.preset, "proposals": a.proposals,
              "points": base.points or "checkpoint's N", "draws": base.draws}
    if "synthetic" in sets:
        run("synthetic", synthetic_split(a.out, a.dataset), a, a.out, report)
    for nm, root in real_sets(a.real, [s for s in REAL_SETS if s in sets]):
        run(nm, root, a, a.out, report)
        if a.seed_sweep:
            seed_sweep(nm, root, a, report)
    stem = a.out / (f"bench_hypotheses_{'_'.join(sets)}" + (f"_N{a.points}" if a.points else "")
                    + ("_per-hypothesis" if base.draws != "shared" else "")
                    + ("" if a.proposals == "flow" else "_" + a.proposals.replace(",", "_")))
    stem.with_suffix(".json").write_text(json.dumps(report, indent=2))
    try:
        plot(report, stem.with_suffix(".png"))
    except ImportError as e:  # matplotlib is optional: the JSON is the result
        print(f"no plot: {e}")


if __name__ == "__main__":
    main()
