"""Cost of one training step of the flow phase against the points per sample N (a benchmark, not a test).

    python -m benchmarks.bench_train_step --dataset data/synth9 --cache-dir runs/cpu45 --points 128,256

Times, on the preset's model (random weights: the cost does not depend on them) and batch, the batch assembly,
the frozen conditioning (encoder + fusion) and a full optimiser step (forward, backward, AdamW) of the flow phase,
each the mean of ``--repeats`` after one warm-up, one thread by default; prints the ratio of each N to the first.
``--cache-dir`` is a run directory whose data cache it reuses (or fills: about 2 min for 240 images).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch

from flose.config import FloseConfig
from flose.model import FloseModel
from flose.training import TrainData


def _mean_s(f, n: int) -> float:
    f()
    t = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--split", default="train_pbr")
    ap.add_argument("--cache-dir", required=True)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--points", default="128,256")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    rows = []
    for n in [int(x) for x in a.points.split(",")]:
        cfg = replace(FloseConfig.preset_config(a.preset), n_points=n)
        data = TrainData(cfg, a.dataset, a.split, a.cache_dir, progress=False)
        torch.manual_seed(0)
        model = FloseModel(cfg)
        model.encoder.eval()
        opt = torch.optim.AdamW(model.flow.parameters(), cfg.train.lr_flow)
        B = cfg.train.micro_batch
        batch = data.batch("flow", 0, range(B), "cpu")

        def step():
            opt.zero_grad(set_to_none=True)
            loss, _ = model.flow_loss(batch)
            loss.backward()
            opt.step()

        rows.append({"points": n, "batch": B,
                     "batch_s": _mean_s(lambda: data.batch("flow", 0, range(B), "cpu"), a.repeats),
                     "conditioning_s": _mean_s(lambda: model.features(batch), a.repeats),
                     "step_s": _mean_s(step, a.repeats)})
    base = rows[0]["step_s"]
    for r in rows:
        r["step_ratio_to_first"] = r["step_s"] / base
        print(f"N={r['points']:5d}  batch {r['batch_s']:.3f} s  conditioning {r['conditioning_s']:.3f} s  "
              f"full step {r['step_s']:.3f} s  (x{r['step_ratio_to_first']:.2f})", flush=True)
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
