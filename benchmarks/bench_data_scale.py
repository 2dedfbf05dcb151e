"""The training data pipeline at scale: preparation time and peak memory of `flose train` against the number of
images, and how fast one DataLoader worker builds samples (a benchmark of the pipeline's cost, not of accuracy).

    PYTHONPATH=src OMP_NUM_THREADS=1 python -m benchmarks.bench_data_scale --src DATA240 --work WORK \\
        --sizes 240,2400,10000 --appearance none --out benchmarks/results/data_scale.json

``--src``: a rendered train_pbr split (``flose synth --out DATA240 --scenes 24 --images-per-scene 10 --splits
train_pbr --width 320 --height 240``). The larger datasets are made by REPLICATING it (:func:`replicate`): scene
``k`` of the copy is scene ``k mod S`` of the source, its JSON files copied and its image folders symlinked, so
the copy costs no rendering; the instances repeat, which measures the pipeline, not what the model learns.

Per size, in a fresh process under ``/usr/bin/time -v``: ``flose train --preset cpu --appearance A --points TRAIN_POINTS
--phase encoder --steps-encoder 3 --stop-at-step 2 --threads 1`` into an empty run directory. Reported: the
preparation's seconds (``TrainData`` construction) and per image, the process's RSS right after the preparation
and its peak (``Maximum resident set size``: the trainer's process; DataLoader workers are separate processes),
the encoder step's seconds (at ``--train-points``, the preset's 128), and in a second process on the prepared cache
the seconds per sample of ``TrainData.sample`` (one process = what one DataLoader worker delivers) at N =
``--points`` and N = ``--train-points``; then the workers one optimiser step at ``--train-points`` needs = batch x
seconds per sample / seconds per step. ``--appearance``: the backend of the runs (default ``rgb``; ``none``:
``--no-appearance``, the cheapest preparation).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

_CHILD_TRAIN = r"""
import json, sys, time
from pathlib import Path
import flose.training.run as run_mod
from flose.cli import main

real = run_mod.TrainData
info = {}

def timed(*a, **k):
    t0 = time.perf_counter()
    d = real(*a, **k)
    info["prep_s"] = time.perf_counter() - t0
    info["instances"] = d.n_instances
    st = Path("/proc/self/status").read_text()
    info["rss_after_prep_mib"] = int(next(l for l in st.splitlines() if l.startswith("VmRSS:")).split()[1]) / 1024
    return d

run_mod.TrainData = timed
rc = main(sys.argv[1:])
if rc:
    sys.exit(rc)
print("BENCH " + json.dumps(info), flush=True)
"""

_CHILD_SAMPLE = r"""
import json, sys, time
import torch
from flose.config import FloseConfig
from flose.training.data import TrainData
torch.set_num_threads(1)
from dataclasses import replace
run, dataset, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
out = {}
for points in sys.argv[4:]:
    cfg = replace(FloseConfig.from_dict(json.loads(open(run + "/config.json").read())), n_points=int(points))
    d = TrainData(cfg, dataset, "train_pbr", run, progress=False)
    d.sample("encoder", 0, 0)
    t0 = time.perf_counter()
    for i in range(n):
        d.sample("encoder", 1, i)
    out[f"sample_s_N{points}"] = (time.perf_counter() - t0) / n
print("BENCH " + json.dumps(out), flush=True)
"""


def replicate(src: Path, dst: Path, images: int, per_scene: int = 10) -> Path:
    """A train_pbr split of ``images`` images built from ``src``'s scenes: JSON copied, image folders symlinked."""
    if (dst / "train_pbr").is_dir():
        return dst
    scenes = sorted(p for p in (src / "train_pbr").iterdir() if p.is_dir())
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "train_pbr").mkdir(parents=True)
    for name in ("camera.json", "synth_config.json"):
        if (src / name).is_file():
            shutil.copy(src / name, tmp / name)
    os.symlink((src / "models").resolve(), tmp / "models")
    for k in range(math.ceil(images / per_scene)):
        s, out = scenes[k % len(scenes)], tmp / "train_pbr" / f"{k:06d}"
        out.mkdir()
        for f in s.iterdir():
            if f.suffix == ".json":
                shutil.copy(f, out / f.name)
            else:
                os.symlink(f.resolve(), out / f.name)
    os.replace(tmp, dst)
    return dst


def _time_v(text: str) -> dict:
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    return {"peak_rss_mib": int(rss.group(1)) / 1024 if rss else None}


def run_size(dataset: Path, work: Path, images: int, points: int, workers: int, samples: int,
             appearance: str = "rgb", train_points: int = 128) -> dict:
    run = work / f"run{images}-{appearance}"
    shutil.rmtree(run, ignore_errors=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH="src")
    cmd = ["/usr/bin/time", "-v", sys.executable, "-c", _CHILD_TRAIN, "-q", "train", "--dataset", str(dataset),
           "--out", str(run), "--preset", "cpu", *(["--no-appearance"] if appearance == "none" else ["--appearance", appearance]),
           "--points", str(train_points), "--phase", "encoder",
           "--steps-encoder", "3", "--stop-at-step", "2", "--threads", "1", "--workers", str(workers)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if r.returncode:
        raise RuntimeError(r.stderr[-3000:])
    row = {"images": images, "appearance": appearance, "workers": workers, "train_points": train_points,
           "wall_s": wall} | _time_v(r.stderr)
    row |= json.loads(next(x for x in r.stdout.splitlines() if x.startswith("BENCH "))[6:])
    row["prep_s_per_image"] = row["prep_s"] / images
    rep = json.loads((run / "train_report.json").read_text())["encoder"]
    row["step_s"] = rep["elapsed_s"] / max(1, rep["steps"])
    row["batch_size"] = json.loads((run / "config.json").read_text())["train"]["batch_size"]
    s = subprocess.run([sys.executable, "-c", _CHILD_SAMPLE, str(run), str(dataset), str(samples), str(points), str(train_points)], env=env,
                       capture_output=True, text=True, check=True)
    row |= json.loads(next(x for x in s.stdout.splitlines() if x.startswith("BENCH "))[6:])
    row[f"samples_per_s_per_worker_N{points}"] = 1.0 / row[f"sample_s_N{points}"]
    # workers that keep one step at N = train_points fed: batch / (samples per second per worker x step seconds)
    row["workers_per_step"] = row["batch_size"] * row[f"sample_s_N{train_points}"] / row["step_s"]
    row["cache_mib"] = sum(f.stat().st_size for f in (run / "cache").rglob("*") if f.is_file()) / 2**20
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--src", type=Path, required=True, help="a rendered train_pbr dataset (e.g. 240 images)")
    ap.add_argument("--work", type=Path, required=True, help="folder for the replicated datasets and the runs")
    ap.add_argument("--sizes", default="240,2400", help="numbers of images (comma-separated)")
    ap.add_argument("--points", type=int, default=2048, help="N of the timed samples")
    ap.add_argument("--train-points", type=int, default=128, help="--points of the flose train runs (the cpu "
                    "preset's; at 2048 the encoder step's own memory, ~8 GB, hides the data's)")
    ap.add_argument("--workers", type=int, default=0, help="--workers of the flose train runs")
    ap.add_argument("--appearance", default="rgb", help="backend spec, or none (--no-appearance)")
    ap.add_argument("--samples", type=int, default=20, help="samples timed per size")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    n_src = sum(len(list((p / "depth").glob("*.png"))) for p in (a.src / "train_pbr").iterdir() if p.is_dir())
    rows = []
    for n in (int(x) for x in a.sizes.split(",")):
        ds = a.src if n == n_src else replicate(a.src, a.work / f"data{n}", n)
        rows.append(run_size(ds, a.work, n, a.points, a.workers, a.samples, a.appearance,
                             a.train_points))
        print(json.dumps(rows[-1]), flush=True)
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps({"src": str(a.src), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
