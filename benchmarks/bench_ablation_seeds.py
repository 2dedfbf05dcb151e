"""The paper's feature ablation (Fig. 4a: both > overlap only > appearance only) over estimator seeds.

    python -m benchmarks.bench_ablation_seeds --run both=RUN --run overlap=RUN_NOAPP --run appearance=RUN_NOOVL \
        --dataset HELDOUT [--dataset ...] [--seeds 0,1,2] [--settings paper,depth16] --out FILE.json

Each run is a ``flose train`` directory (``--no-appearance``: overlap only, ``--no-overlap``: appearance only),
trained for the same steps on the same data. Each setting runs ``predict_dataset`` (GT visible masks) and
``evaluate_results`` once per model, dataset and estimator seed (flow noise, point subsets, RANSAC):

- ``paper``: the paper's inference (K = 10, one sample, fitness selection, no refinement);
- ``depth16``: the ``accurate`` preset with ``select=depth`` (K = 2, 16 hypotheses, N = 128, refinement 4), so the
  appearance check, which only a model with appearance features could use, is the same for all.

The JSON holds the AR per seed, mean and spread (max - min) per model, setting and dataset, and whether each step of
the ordering holds on the mean and beyond the spread (the better model's worst seed above the worse one's best).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.bench_pipeline import _holds
from flose.eval.evaluate import evaluate_results
from flose.inference.config import InferenceConfig
from flose.inference.dataset import predict_dataset
from flose.inference.estimator import PoseEstimator
from flose.io.files import write_json

SETTINGS = {
    "paper": lambda: InferenceConfig.preset("paper"),
    "depth16": lambda: InferenceConfig.preset("accurate", select="depth"),
}
ORDER = ["both", "overlap", "appearance"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", action="append", required=True, help="NAME=RUN_DIR (names: both, overlap, appearance)")
    ap.add_argument("--dataset", action="append", required=True, type=Path)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--settings", default="paper,depth16")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    runs = dict(r.split("=", 1) for r in a.run)
    seeds = [int(s) for s in a.seeds.split(",")]
    report = {"runs": runs, "seeds": seeds, "datasets": [str(d) for d in a.dataset], "ar": {}, "orderings": {}}
    work = a.out.parent / f"{a.out.stem}_csv"
    work.mkdir(parents=True, exist_ok=True)
    for setting in a.settings.split(","):
        for name, run in runs.items():
            for s in seeds:
                cfg = SETTINGS[setting]().replace(seed=s, threads=a.threads)
                est = PoseEstimator(run, cfg)
                for d in a.dataset:
                    csv = work / f"{setting}_{name}_{d.name}_s{s}.csv"
                    t0 = time.perf_counter()
                    predict_dataset(est, d, "test", csv, resume=False, progress=False)
                    ar = evaluate_results(d, "test", csv, progress=False)["bop19_average_recall"]
                    report["ar"].setdefault(setting, {}).setdefault(d.name, {}).setdefault(name, []).append(float(ar))
                    print(f"{setting} {name} {d.name} seed {s}: AR {ar:.3f} ({time.perf_counter() - t0:.0f} s)",
                          flush=True)
                write_json(a.out, report)
        for d in a.dataset:
            vals = report["ar"][setting][d.name]
            report.setdefault("summary", {}).setdefault(setting, {})[d.name] = {
                n: {"mean": float(np.mean(v)), "spread": float(np.ptp(v))} for n, v in vals.items()}
            order = [n for n in ORDER if n in vals]
            report["orderings"].setdefault(setting, {})[d.name] = _holds(vals, order)
        write_json(a.out, report)


if __name__ == "__main__":
    main()
