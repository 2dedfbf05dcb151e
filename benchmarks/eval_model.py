"""Held-out quality of a trained run (no pose solver yet): overlap F1 vs the all-positive baseline, the
inlier ratio of the flow's T_hat vs T^r at tau = 0.5/1/2/3/5/10 % of the diameter (paper Fig. 5) for K Euler
steps, and two diagnostics that say *why* a model is or is not useful:

* ``mean_baseline``: the error of predicting every point at the centroid of T^r (the spread of T^r). A flow
  whose K=1 error is close to it has learned the mean shape, not the pose.
* ``feature_match``: how much correspondence the conditioning carries before the flow: for every target point,
  the query point of the same sample with the most similar feature (cosine), for the appearance features S, the
  encoder features O, the fused F, and random features (chance); and the distance from T^r to its nearest query
  point (the resolution floor of N query points).

``--train`` repeats everything on training instances (same draw protocol, augmented as in training): equal
numbers on both splits mean under-fitting, a large gap over-fitting.

    python -m benchmarks.eval_model --run RUN_DIR --dataset DIR [--split train_pbr] [--n 64] [--steps 1,10,20] [--train]

Uses the run's held-out images (the validation split of the training data, never trained on).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from flose.features.overlap.losses import feature_partners, overlap_f1
from flose.checkpoint import load_checkpoint
from flose.training import TrainData

TAUS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.10)


def _err_stats(err: torch.Tensor) -> dict:
    return {"median_err_diam": float(err.median()),
            "inlier_ratio": {f"{100 * tau:g}%": float((err < tau).float().mean()) for tau in TAUS}}


def feature_match(batch: dict, f_q: torch.Tensor, f_t: torch.Tensor) -> dict:
    """Nearest query point in feature space (cosine) for each target point, error vs T^r in diameters."""
    return _err_stats((feature_partners(f_q, f_t, batch["q"]) - batch["t_r"]).norm(dim=-1))


def evaluate(model, data, n: int, steps: list[int], val: bool) -> dict:
    batch = data.batch("flow", 0, range(n), "cpu", val=val)
    N = batch["q"].shape[1]
    res = {}
    with torch.no_grad():
        _, parts = model.overlap_loss(batch)
        res["overlap"] = overlap_f1(parts["logits"], parts["labels"])
        pos = float(parts["labels"].mean())
        res["overlap"]["positive_rate"] = pos
        res["overlap"]["all_positive_f1"] = 2 * pos / (1 + pos)
        tr = batch["t_r"]
        res["mean_baseline"] = _err_stats((tr - tr.mean(1, keepdim=True)).norm(dim=-1))
        fm = {"nearest_query_point_median_diam": float(torch.cdist(tr, batch["q"]).min(-1).values.median())}
        if model.cfg.use_appearance:
            fm["S_appearance"] = feature_match(batch, batch["feat_q"], batch["feat_t"])
        if model.cfg.use_overlap:
            o_q, o_t = model.encoder.features(batch["q"], batch["q_nrm"], batch["t"], batch["t_nrm"])
            fm["O_encoder"] = feature_match(batch, o_q, o_t)
        F = model.features(batch)
        fm["F_fused"] = feature_match(batch, F[:, :N], F[:, N:])
        g = torch.Generator().manual_seed(1)
        fm["random"] = feature_match(batch, torch.randn(F[:, :N].shape, generator=g), torch.randn(F[:, N:].shape, generator=g))
        res["feature_match"] = fm
        g = torch.Generator().manual_seed(0)
        cond = model.condition(batch)
        for K in steps:
            t0 = time.perf_counter()
            t_hat = model.sample(batch, K, generator=g, cond=cond)
            dt = time.perf_counter() - t0
            res[f"K={K}"] = {**_err_stats((t_hat - tr).norm(dim=-1)), "seconds_per_object": dt / n}
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="train_pbr")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--steps", default="1,10,20")
    ap.add_argument("--train", action="store_true", help="also evaluate on training instances")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, cfg = load_checkpoint(a.run)
    data = TrainData(cfg, a.dataset, a.split, a.run, progress=False)
    if not len(data.val_idx):
        raise SystemExit(f"{a.dataset}/{a.split} has no held-out images (val_fraction {cfg.train.val_fraction} of the "
                         "images, picked by a hash of scene/image ids): pass a larger split")
    steps = [int(k) for k in a.steps.split(",")]
    res = {"run": str(a.run), "n_samples": a.n, "val_instances": len(data.val_idx),
           "held_out": evaluate(model, data, a.n, steps, val=True)}
    if a.train:
        res["train"] = evaluate(model, data, a.n, steps, val=False)
    print(json.dumps(res, indent=2))
    if a.out:
        a.out.write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
