"""Several flow samples per object, and how to pick one: ICP fitness (the paper's criterion) vs depth verification.

    python benchmarks/bench_hypotheses.py [--checkpoint RUN] [--hypotheses 1,4,8] [--steps 2,10] [--out bench_out]

On the demo's synthetic test split (built-in objects, seed 1000; generated into ``OUT/synth`` if absent) and the
real LM-O / TYO-L images (GT visible masks). For each K in ``--steps`` and H in ``--hypotheses``: BOP AR with
``select="fitness"`` and ``select="depth"`` (:mod:`flose.registration.verify`), seconds per object by stage, and
``best-of-H``: the hypothesis closest to the ground truth by MSSD (how much a better verifier could gain; not an
exact AR ceiling, since AR also scores VSD and MSPD).
``--seed-sweep N``: on the real images (one object each), the largest K, H again with seeds 0..N-1 (MSSD /
diameter per seed). ``--refine R[,R2]`` (``--flips 0,1``): the R best hypotheses (and their 180-degree turns)
refined on the dense target cloud and chosen again (``PoseEstimator(refine=R, flips=...)``). Results:
``OUT/bench_hypotheses_SETS.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from flose.io.bop import BopDataset
from flose.eval.metrics import mssd
from flose.geometry.symmetry import symmetry_transformations
from flose.inference.estimator import PoseEstimator

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import collect, gt_lookup, score  # noqa: E402


class BestOfH(PoseEstimator):
    """Diagnostic selector: keeps the hypothesis with the lowest MSSD to the ground truth (what a verifier
    that knew the MSSD would pick from the same samples). ``gt``: request key -> (R, t); ``syms``: obj_id -> (Rs, ts)."""

    def __init__(self, *args, gt=None, syms=None, **kw):
        super().__init__(*args, **kw)
        self.gt, self.syms = gt, syms

    def choose_hypothesis(self, r, tc, st, cand):
        R, t = self.gt[r.key]
        Rs, ts = self.syms[int(r.model.obj_id)]
        errs = [mssd(*c.model_to_camera(), R, t, r.model.vertices, Rs, ts) if c.ok else np.inf for c in cand]
        return int(np.argmin(errs))


def run(name, ds_root, a, out, report):
    ds = BopDataset(ds_root)
    gt = gt_lookup(ds)
    res = {}
    for K in [int(k) for k in a.steps.split(",")]:
        for H in [int(h) for h in a.hypotheses.split(",")]:
            for R in [int(x) for x in a.refine.split(",")]:
                for fl in ([bool(int(x)) for x in a.flips.split(",")] if R else [True]):
                    for sel in (("fitness",) if H == 1 and not R else a.selects.split(",")):
                        kw = dict(steps=K, hypotheses=H, threads=a.threads, points=a.points, draws=a.draws, refine=R, flips=fl,
                                  seed=a.seed, solver=a.solver)
                        if sel == "best-of-H":
                            syms = {o: symmetry_transformations(ds.models_info[o].symmetries) for o in ds.models_info}
                            est = BestOfH(a.checkpoint, **kw, gt=gt, syms=syms)
                        else:
                            est = PoseEstimator(a.checkpoint, select=sel, **kw)
                        t0 = time.perf_counter()
                        items = collect(est, ds, max_images=a.max_images)
                        wall = time.perf_counter() - t0
                        key = (f"K={K} H={H} " + (f"N={a.points} " if a.points else "")
                               + ("per-hypothesis-draws " if a.draws != "shared" else "")
                               + (f"refine={R}{'' if fl else ' no-flips'} " if R else "") + (f"seed={a.seed} " if a.seed else "")
                               + (f"solver={a.solver} " if a.solver != "ransac+icp" else "") + sel)
                        res[key] = {**score(ds_root, [(r.key, e.R, e.t, e.score, dt) for r, e, dt in items],
                                            out / f"{name}_{key.replace(' ', '_')}.csv", subset=a.max_images is not None),
                                    "seconds_per_object": {k: float(np.mean([e.times.get(k, 0) for _, e, _ in items]))
                                                           for k in ("encoder", "flow", "solver", "verify", "total")},
                                    "wall_seconds": wall, "n_objects": len(items)}
                        print(name, key, res[key], flush=True)
    report[name] = res


def seed_sweep(name, ds_root, a, report):
    """Real images are single objects: repeat K, H = the largest with seeds 0..n-1 and report MSSD / diameter."""
    ds = BopDataset(ds_root)
    gt = gt_lookup(ds)
    K, H, ref = int(a.steps.split(",")[-1]), int(a.hypotheses.split(",")[-1]), int(a.refine.split(",")[-1])
    fl = bool(int(a.flips.split(",")[-1]))
    out = {}
    for sel in [x for x in a.selects.split(",") if x != "best-of-H"]:
        errs = []
        for seed in range(a.seed_sweep):
            est = PoseEstimator(a.checkpoint, steps=K, hypotheses=H, select=sel, seed=seed, threads=a.threads, points=a.points,
                                draws=a.draws, refine=ref, flips=fl)
            for r, e, _ in collect(est, ds):
                R, t = gt[r.key]
                Rs, ts = symmetry_transformations(ds.models_info[int(r.model.obj_id)].symmetries)
                errs.append(float(mssd(e.R, e.t, R, t, r.model.vertices, Rs, ts) / r.diameter))
        out[f"K={K} H={H} " + (f"refine={ref}{'' if fl else ' no-flips'} " if ref else "") + sel] = {"mssd_over_diameter_per_seed": errs}
        print(name, "seeds", sel, [round(x, 3) for x in errs], flush=True)
    report.setdefault(name + "_seeds", {}).update(out)


def plot(report: dict, path: Path) -> None:
    """AR vs seconds per object, one line per (set, selection), one point per H."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, res in report.items():
        if not isinstance(res, dict) or name.endswith("_seeds"):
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
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--dataset", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--steps", default="2,10")
    ap.add_argument("--hypotheses", default="1,4,8")
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--points", type=int, default=None, help="points per flow sample (default: the checkpoint's N)")
    ap.add_argument("--draws", default="shared", help="shared | per-hypothesis (each hypothesis its own point subsample)")
    ap.add_argument("--selects", default="fitness,depth,best-of-H", help="selections to run for H > 1")
    ap.add_argument("--solver", default="ransac+icp", help="pose solver of every run (svd, svd+icp, ransac, ransac+icp, ...)")
    ap.add_argument("--seed", type=int, default=0, help="estimator seed (flow noise, point subsets) of the runs")
    ap.add_argument("--refine", default="0", help="comma list: best hypotheses refined on the dense cloud (0 = off)")
    ap.add_argument("--flips", default="1", help="comma list of 0/1: with --refine, also the 180-degree turns")
    ap.add_argument("--seed-sweep", type=int, default=0, help="real sets: repeat the largest K, H with this many seeds")
    ap.add_argument("--max-images", type=int, default=None, help="first images of each set only (quick runs)")
    ap.add_argument("--sets", default="synthetic,lmo,tyol", help="which test sets to run")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    ds_root = a.dataset
    if ds_root is None and "synthetic" in a.sets:
        from flose.synth import generate_dataset

        ds_root = a.out / "synth"
        if not (ds_root / "test").is_dir():
            generate_dataset(ds_root, scenes=3, images_per_scene=5, seed=1000, splits=("test",), overwrite=True)
    report = {"checkpoint": a.checkpoint or "packaged default", "points": a.points or "checkpoint's N", "draws": a.draws}
    sets = a.sets.split(",")
    if "synthetic" in sets:
        run("synthetic", ds_root, a, a.out, report)
    for nm in [s for s in ("lmo", "tyol") if s in sets]:
        if (a.real / nm / "test").is_dir():
            run(nm, a.real / nm, a, a.out, report)
            if a.seed_sweep:
                seed_sweep(nm, a.real / nm, a, report)
        else:
            print(f"skipping real {nm}: {a.real / nm} not found (run from the repo root or pass --real)", flush=True)
    stem = a.out / (f"bench_hypotheses_{'_'.join(sets)}" + (f"_N{a.points}" if a.points else "")
                    + ("_per-hypothesis" if a.draws != "shared" else ""))
    stem.with_suffix(".json").write_text(json.dumps(report, indent=2))
    plot(report, stem.with_suffix(".png"))


if __name__ == "__main__":
    main()
