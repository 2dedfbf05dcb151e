"""Evaluation speed, this checkout against another checkout of Flose (e.g. the base commit), same run, same load.

    git worktree add /tmp/evalbase <base commit>
    python -m benchmarks.bench_eval_ab --other /tmp/evalbase/src --synth DATASET [--rounds 3] [--out ab.json]

Each measurement is a fresh process (``--child``) that imports the library from one ``src`` folder (this checkout's or
``--other``), imports numpy/trimesh/open3d untimed, builds the estimates (fixed seeds) and times one
:func:`flose.eval.evaluate.evaluate_results` call; the two sides alternate, round after round. Sets:

* ``vectors``: ``../shared/testvectors/bop_metrics_dataset``, 13 perturbed copies of each of the 80 targets' GT (up to
  10 degrees, ~5 mm; 1040 estimates, all evaluated: n_top = 0), as ``benchmarks/bench_eval.py``;
* ``synth``: a ``flose synth`` test split (``--synth``), one estimate per GT (up to 5 degrees, ~5 mm), BOP 2019
  selection, as ``benchmarks/bench_scale.py``.

Every run also writes its raw errors (``return_details``); the report says whether both sides' errors and scores
are equal bit for bit. ``--workers`` adds runs of this checkout with that many processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VECTORS = REPO.parent / "shared" / "testvectors" / "bop_metrics_dataset"


def estimates(root: Path, kind: str):
    """The estimates of one set (see the module doc); deterministic."""
    import numpy as np

    from flose.geometry.rigid import axis_angle_to_R
    from flose.io.bop import BopDataset
    from flose.types import Estimate

    rng = np.random.default_rng(0)
    ds = BopDataset(root, models_dir="models_eval" if (root / "models_eval").is_dir() else None)
    per, deg = (13, 10.0) if kind == "vectors" else (1, 5.0)
    out = []
    objs_of: dict = {}
    for t in ds.targets("test"):
        objs_of.setdefault((t.scene_id, t.im_id), set()).add(t.obj_id)
    for (sc, im), objs in sorted(objs_of.items()):
        for g in ds.scene_gt("test", sc)[im]:
            if g.obj_id not in objs:
                continue
            for _ in range(per):
                R = axis_angle_to_R(rng.normal(size=3), np.radians(rng.uniform(0, deg))) @ g.R
                out.append(Estimate(sc, im, g.obj_id, float(rng.random()), R, g.t + rng.normal(size=3) * 5, 1.0))
    return out


def child(a) -> None:
    import numpy  # noqa: F401  (imports untimed)
    import open3d  # noqa: F401
    import trimesh  # noqa: F401

    from flose.eval.evaluate import evaluate_results

    root = Path(a.root)
    ests = estimates(root, a.kind)
    kw = dict(progress=False, return_details=True, vsd=bool(a.vsd), n_top=0 if a.kind == "vectors" else -1)
    if a.workers > 1:
        kw["workers"] = a.workers
    t0 = time.perf_counter()
    s = evaluate_results(root, "test", ests, **kw)
    sec = time.perf_counter() - t0
    Path(a.details).write_text(json.dumps({"details": s.pop("details"), "scores": s}))
    print(json.dumps({"seconds": sec, "estimates": len(ests), "targets": s["num_targets"],
                      "AR": s["bop19_average_recall"]}))


def run_one(src: str, root: Path, kind: str, vsd: bool, workers: int, details: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=f"{src}{os.pathsep}{REPO}")
    cmd = [sys.executable, "-m", "benchmarks.bench_eval_ab", "--child", "--root", str(root), "--kind", kind,
           "--vsd", str(int(vsd)), "--workers", str(workers), "--details", str(details)]
    p = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, check=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--root", default=None)
    ap.add_argument("--kind", default="vectors")
    ap.add_argument("--vsd", type=int, default=1)
    ap.add_argument("--details", default=None)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--other", type=Path, help="src folder of the other checkout (the base)")
    ap.add_argument("--synth", type=Path, default=None, help="a flose synth dataset with a test split")
    ap.add_argument("--sets", default="vectors,synth")
    ap.add_argument("--metrics", default="all,mssd_mspd")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    if a.child:
        return child(a)
    tmp = Path(tempfile.mkdtemp(prefix="eval_ab_"))
    sides = {"base": str(a.other.resolve()), "new": str(REPO / "src")}
    rows = []
    for kind in a.sets.split(","):
        root = VECTORS if kind == "vectors" else a.synth
        for metric in a.metrics.split(","):
            vsd = metric == "all"
            times = {k: [] for k in sides}
            if a.workers > 1:
                times[f"new_workers{a.workers}"] = []
            info = {}
            for r in range(a.rounds):
                for side in times:
                    src = sides["new" if side.startswith("new") else side]
                    w = a.workers if side.startswith("new_workers") else 1
                    res = run_one(src, root, kind, vsd, w, tmp / f"{kind}_{metric}_{side}.json")
                    times[side].append(res["seconds"])
                    info = {k: res[k] for k in ("estimates", "targets")}
                    print(kind, metric, side, r, json.dumps(res), flush=True)
            same = {side: json.loads((tmp / f"{kind}_{metric}_{side}.json").read_text())
                    == json.loads((tmp / f"{kind}_{metric}_base.json").read_text()) for side in times}
            med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
            rows.append(dict(set=kind, metrics=metric, **info, seconds=times, median=med,
                             speedup={k: med["base"] / v for k, v in med.items()}, identical_to_base=same))
            print(json.dumps(rows[-1]), flush=True)
    res = {"rows": rows, "load_average": list(os.getloadavg()), "cpus": os.cpu_count()}
    print(json.dumps(res, indent=2))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
