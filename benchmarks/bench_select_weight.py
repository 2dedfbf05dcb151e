"""How the refined candidates of one object are chosen: depth check alone vs depth + w x appearance agreement.

For every object of the demo's synthetic split, the held-out synthetic split and the real LM-O / TYO-L images
(estimator seeds 0-4 on the real ones), the accurate pipeline (K = 2, H = 16, N = 128, refine 4 with turns) is run
once; for each refined candidate the depth check (:func:`flose.registration.verify.depth_consistency`), the
appearance agreement (:func:`flose.registration.verify.appearance_agreement`) and the MSSD / diameter to the
ground truth are recorded. Then, offline, each weight w picks ``argmax depth + w * agreement`` per object and the
share of objects whose pick is right (MSSD < 0.1 of the diameter) is reported, next to ``oracle`` (the best
candidate: what any selector could reach from these candidates).

    python benchmarks/bench_select_weight.py --checkpoint RUN --synthetic DIR --held-out DIR [--out FILE.json]

(``--synthetic``: ``flose synth --out DIR --scenes 3 --images-per-scene 5 --seed 1000 --splits test``, the demo's
split; ``--held-out``: the same with ``--seed 2000``.) The candidates come from the ``depth`` selection's refinement
(its top 4 by depth), so w changes only the final choice here; ``PoseEstimator(select="depth+appearance")`` also
uses the sum to pick the 4 it refines. On the real sets the JSON also keeps every candidate per seed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_pipeline import collect, gt_lookup  # noqa: E402

from flose.io.bop import BopDataset
from flose.eval.metrics import mssd
from flose.geometry.symmetry import symmetry_transformations
from flose.inference.estimator import PoseEstimator

WEIGHTS = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0)


class Recorder(PoseEstimator):
    """select='depth'; records (MSSD / diameter, depth check, appearance agreement) of each refined candidate."""

    def __init__(self, *a, gt=None, syms=None, **kw):
        super().__init__(*a, **kw)
        self.gt, self.syms, self.log = gt, syms, []

    def choose_hypothesis(self, r, tc, st, cand):
        b = super().choose_hypothesis(r, tc, st, cand)
        if cand and "refined_from" in cand[0].info:
            R, t = self.gt[r.key]
            Rs, ts = self.syms[int(r.model.obj_id)]
            rows = []
            for c in cand:  # the pipeline's own depth check and appearance agreement of each candidate
                e = mssd(*c.model_to_camera(), R, t, r.model.vertices, Rs, ts) / r.diameter if c.ok else np.inf
                rows.append((float(e), float(self._check(r, tc, st, c)), float(self._look(r, tc, st, c))))
            self.log.append({"key": [int(x) for x in r.key], "rows": rows})
        return b


def success(log: list, w: float | None, tau: float = 0.1) -> float:
    """Share of objects whose candidate picked by depth + w * agreement (None: the best one) is within tau."""
    ok = []
    for item in log:
        e, d, a = (np.array(x) for x in zip(*item["rows"]))
        k = int(np.argmin(e)) if w is None else int(np.argmax(d + w * a))
        ok.append(e[k] < tau)
    return float(np.mean(ok)) if ok else float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--synthetic", type=Path, required=True)
    ap.add_argument("--held-out", type=Path, required=True)
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    sets = [("synthetic", a.synthetic, [0]), ("held_out", a.held_out, [0])]
    sets += [(n, a.real / n, list(range(5))) for n in ("tyol", "lmo") if (a.real / n / "test").is_dir()]
    report = {"checkpoint": a.checkpoint or "packaged default", "sets": {}}
    for name, root, seeds in sets:
        ds = BopDataset(root)
        gt = gt_lookup(ds)
        syms = {o: symmetry_transformations(ds.models_info[o].symmetries) for o in ds.models_info}
        log = []
        for seed in seeds:
            est = Recorder(a.checkpoint, steps=2, hypotheses=16, points=128, select="depth", refine=4, seed=seed,
                           threads=a.threads, gt=gt, syms=syms)
            collect(est, ds)
            log += est.log
        res = {"objects": len(log), "oracle": success(log, None), **{f"w={w:g}": success(log, w) for w in WEIGHTS}}
        if name in ("tyol", "lmo"):  # one object per seed: keep each candidate (MSSD / diameter, depth, agreement)
            res["candidates_per_seed"] = [[[round(x, 4) for x in row] for row in item["rows"]] for item in log]
        report["sets"][name] = res
        print(name, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in res.items()}), flush=True)
    if a.out:
        a.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
