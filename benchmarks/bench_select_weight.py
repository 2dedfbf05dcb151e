"""How the refined candidates of one object are chosen: depth check alone vs depth + w x appearance agreement.

For every object of the demo's synthetic split, the held-out synthetic split and the real LM-O / TYO-L images
(estimator seeds 0-4 on the real ones), the accurate pipeline (K = 2, H = 16, N = 128, refine 4 with turns) is run
once; for each refined candidate the depth check (:func:`flose.registration.verify.depth_consistency`), the
appearance agreement (:func:`flose.registration.verify.appearance_agreement`) and the MSSD / diameter to the
ground truth are recorded. Then, offline, each weight w picks ``argmax depth + w * agreement`` per object and the
share of objects whose pick is right (MSSD < 0.1 of the diameter) is reported, next to ``oracle`` (the best
candidate: what any selector could reach from these candidates).

    python -m benchmarks.bench_select_weight --checkpoint RUN --synthetic DIR --held-out DIR [--out FILE.json] \
        [--sets synthetic,held_out,tyol,lmo] [--real-seeds 5]

(``--synthetic``: ``flose synth --out DIR --scenes 3 --images-per-scene 5 --seed 1000 --splits test``, the demo's
split; ``--held-out``: the same with ``--seed 2000``.) The candidates come from the ``depth`` selection's refinement
(its top 4 by depth), so w changes only the final choice here; ``PoseEstimator(select="depth+appearance")`` also
uses the sum to pick the 4 it refines. On the real sets the JSON also keeps every candidate per seed. The recording
is a selector (:class:`Recorder`) that wraps the ``depth`` one: the estimator itself is not changed.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.common import collect, gt_lookup, inference_config, make_estimator, mssd_over_diameter, symmetries
from flose.inference.selection import DepthSelector
from flose.io.bop import BopDataset

WEIGHTS = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0)


class Recorder(DepthSelector):
    """The ``depth`` selection; records (MSSD / diameter, depth check, appearance agreement) of each refined
    candidate (the pipeline's own checks of each: :class:`flose.inference.selection.Hypothesis`)."""

    def __init__(self, gt: dict, syms: dict):
        self.gt, self.syms, self.log = gt, syms, []

    def keys(self, view, hyps):
        if hyps and "refined_from" in hyps[0].pose.info:  # the refiner's final choice, not its pick of the top 4
            rows = [(mssd_over_diameter(view, *h.pose.model_to_camera(), self.gt, self.syms) if h.pose.ok else np.inf,
                     float(h.depth_check(view)), float(h.appearance_check(view))) for h in hyps]
            self.log.append({"key": [int(x) for x in view.request.key], "rows": rows})
        return super().keys(view, hyps)


def success(log: list, w: float | None, tau: float = 0.1) -> float:
    """Share of objects whose candidate picked by depth + w * agreement (None: the best one) is within tau."""
    ok = []
    for item in log:
        e, d, a = (np.array(x) for x in zip(*item["rows"]))
        k = int(np.argmin(e)) if w is None else int(np.argmax(d + w * a))
        ok.append(e[k] < tau)
    return float(np.mean(ok)) if ok else float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--synthetic", type=Path, required=True)
    ap.add_argument("--held-out", type=Path, required=True)
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"))
    ap.add_argument("--real-seeds", type=int, default=5, help="estimator seeds 0..N-1 on the real sets")
    ap.add_argument("--sets", default="synthetic,held_out,tyol,lmo", help="which sets to run")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    want = a.sets.split(",")
    sets = [(n, root, [0]) for n, root in (("synthetic", a.synthetic), ("held_out", a.held_out)) if n in want]
    sets += [(n, a.real / n, list(range(a.real_seeds))) for n in ("tyol", "lmo") if n in want and (a.real / n / "test").is_dir()]
    report = {"checkpoint": a.checkpoint or "packaged default", "sets": {}}
    for name, root, seeds in sets:
        ds = BopDataset(root)
        rec = Recorder(gt_lookup(ds), symmetries(ds))
        for seed in seeds:
            cfg = inference_config("accurate", steps=2, hypotheses=16, points=128, select="depth", refine=4, flips=True,
                                   seed=seed, threads=a.threads)
            est = make_estimator(a.checkpoint, cfg)
            est.selector = rec
            collect(est, ds)
        log = rec.log
        res = {"objects": len(log), "oracle": success(log, None), **{f"w={w:g}": success(log, w) for w in WEIGHTS}}
        if name in ("tyol", "lmo"):  # one object per seed: keep each candidate (MSSD / diameter, depth, agreement)
            res["candidates_per_seed"] = [[[round(x, 4) for x in row] for row in item["rows"]] for item in log]
        report["sets"][name] = res
        print(name, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in res.items()}), flush=True)
    if a.out:
        a.out.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
