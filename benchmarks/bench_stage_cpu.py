"""Seconds per object per stage as CPU time of this process, for A/B timings on a shared machine.

    python -m benchmarks.bench_stage_cpu --dataset SYNTH --preset accurate --images 4 [--set refine_iterations=30]

The estimator's stage clock (``time.perf_counter``) is replaced by ``time.process_time``: other jobs on the cores
then inflate the figures far less than they inflate wall seconds (not at all only on an idle machine: caches and
memory bandwidth are shared). Open3D's ray casting (the depth check, in ``verify``) runs on every core, so that
stage's CPU seconds can exceed its wall seconds. The first image is run once before the timed pass (imports,
query features). To time code before a change, run the same command with ``PYTHONPATH=OLD_CHECKOUT/src``;
interleave the two and repeat (docs/speed.md#accurate-preset-at-1-s).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import types
from pathlib import Path

import torch

import flose.inference.estimator as estimator_module
from flose.inference.config import InferenceConfig
from flose.inference.dataset import predict_dataset
from benchmarks.bench_presets import parse_candidate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--preset", default="accurate")
    ap.add_argument("--set", default="", help="field=value,... replacing preset fields")
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--tag", default="")
    a = ap.parse_args()
    torch.set_num_threads(1)
    estimator_module.time = types.SimpleNamespace(perf_counter=time.process_time)
    cfg = InferenceConfig.preset(a.preset, threads=1, **parse_candidate(a.set))
    est = estimator_module.PoseEstimator(None, cfg)
    with tempfile.TemporaryDirectory() as tmp:
        predict_dataset(est, a.dataset, "test", Path(tmp) / "warm.csv", resume=False, progress=False, max_images=1)
        s = predict_dataset(est, a.dataset, "test", Path(tmp) / "run.csv", resume=False, progress=False,
                            max_images=a.images)
    per = {k: round(v, 4) for k, v in s["mean_seconds_per_object"].items() if k != "query_prep"}
    print(json.dumps({"tag": a.tag, "preset": a.preset, "set": a.set, "estimates": s["estimates"],
                      "cpu_s_per_object": per, "load_average": os.getloadavg()}), flush=True)


if __name__ == "__main__":
    main()
