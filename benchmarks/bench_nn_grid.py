"""Would a per-object lookup grid beat the KD-tree for the ICP's nearest-neighbour queries? Measured on the queries
an inference run really makes.

    python -m benchmarks.bench_nn_grid --dataset data/synth_test --images 4 [--cells 1,2,3] [--k 4,8]
        [--max-queries 400000] [--out benchmarks/results/nn_grid.json]

1. Runs ``predict_dataset`` (packaged checkpoint, the ``accurate`` preset, one thread) on the first ``--images``
   images and records every point that the batched ICP (``flose.registration.icp``) sends to ``cKDTree.query``
   (solver and refinement), per model.
2. For each model and each grid (cell size c mm, K candidates): the K nearest model points within 2 x dmax of
   every cell centre (the KD query ``_Batch`` makes, done once per object). A query point x in a cell takes the
   cell's candidates; the nearest of them is provably its nearest model point when its distance is at most
   ``b - |x - centre|`` (b: the K-th candidate's distance), the test ``_Batch`` already applies to reused
   candidates. ``hit``: the share of queries the grid answers (the rest would still need the KD query),
   ``wrong``: answers that differ from the KD query's (must be 0), and the CPU microseconds per query of the
   lookup, of the KD query (k = 4 within 2 dmax, as ``_Batch``), the grid's build time and memory.

The lookup pays only if ``lookup + (1 - hit) x kd`` is well under ``kd``. docs/speed.md#nearest-neighbours-a-grid.
"""

from __future__ import annotations

import argparse
import importlib
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from flose.inference.config import InferenceConfig
from flose.inference.dataset import predict_dataset
from flose.inference.estimator import PoseEstimator
from flose.io.files import write_json

icp_module = importlib.import_module("flose.registration.icp")  # the module, not the function flose.registration.icp


def capture(dataset: Path, images: int) -> dict:
    """{(model id, dmax): (model points (M, 3), query points (Q, 3))} of one accurate-preset run."""
    rec: dict = {}
    orig = icp_module._Batch._query

    def recording(self, sel):
        for g, rows in self.rows:
            model, dm = self.models[g]
            bi, ni = np.nonzero(sel[rows])
            if not isinstance(rows, slice):
                bi = rows[bi]
            rec.setdefault((id(model), float(dm)), [model.points, []])[1].append(self.X[bi, ni].copy())
        return orig(self, sel)

    icp_module._Batch._query = recording
    try:
        est = PoseEstimator(None, InferenceConfig(threads=1))
        with tempfile.TemporaryDirectory() as tmp:
            predict_dataset(est, dataset, "test", Path(tmp) / "r.csv", resume=False, progress=False, max_images=images)
    finally:
        icp_module._Batch._query = orig
    return {k: (v[0], np.concatenate(v[1])) for k, v in rec.items()}


def grid_row(P: np.ndarray, X: np.ndarray, dm: float, c: float, K: int, tree: cKDTree, kd_ref) -> dict:
    ub = 2.0 * dm
    t0 = time.process_time()
    lo = P.min(0) - ub
    n = np.ceil((P.max(0) + ub - lo) / c).astype(int) + 1
    cells = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    centre = lo + (cells + 0.5) * c
    dc, jc = tree.query(centre, k=K, distance_upper_bound=ub)
    build = time.process_time() - t0
    t0 = time.process_time()
    ci = np.floor((X - lo) / c).astype(np.int64)
    inside = np.all((ci >= 0) & (ci < n), 1)
    ci = np.clip(ci, 0, n - 1)
    lin = (ci[:, 0] * n[1] + ci[:, 1]) * n[2] + ci[:, 2]
    cand, b = jc[lin], np.where(np.isfinite(dc[lin, -1]), dc[lin, -1], ub)
    diff = P[np.minimum(cand, len(P) - 1)] - X[:, None]
    d2 = np.einsum("qki,qki->qk", diff, diff)
    d2[cand >= len(P)] = np.inf
    a = d2.argmin(1)
    m = np.sqrt(d2[np.arange(len(X)), a])
    slack = b - np.linalg.norm(X - centre[lin], axis=1)
    exact = inside & ((m <= slack) | ((m >= dm) & (slack >= dm)))
    lookup = time.process_time() - t0
    j = np.where(m < dm, cand[np.arange(len(X)), a], -1)
    return {"cell_mm": c, "k": K, "cells": int(len(centre)), "build_s": round(build, 2),
            "memory_mb": round((jc.nbytes + dc.nbytes) / 2 ** 20, 1), "hit": round(float(exact.mean()), 3),
            "wrong": int((j[exact] != kd_ref[exact]).sum()), "lookup_us": round(lookup / len(X) * 1e6, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--images", type=int, default=4)
    ap.add_argument("--cells", default="1,2,3", help="cell sizes, mm")
    ap.add_argument("--k", default="4,8", help="candidates per cell")
    ap.add_argument("--max-queries", type=int, default=400_000, help="per model")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    models = []
    for (_, dm), (P, X) in capture(a.dataset, a.images).items():
        Xs = X[:a.max_queries]
        tree = cKDTree(P)
        t0 = time.process_time()
        dd, jj = tree.query(Xs, k=4, distance_upper_bound=2 * dm)
        kd = (time.process_time() - t0) / len(Xs) * 1e6
        ref = np.where(dd[:, 0] < dm, jj[:, 0], -1)
        rows = [grid_row(P, Xs, dm, float(c), int(k), tree, ref) for c in a.cells.split(",") for k in a.k.split(",")]
        for r in rows:
            r["effective_us"] = round(r["lookup_us"] + (1 - r["hit"]) * kd, 2)
        models.append({"model_points": len(P), "dmax_mm": dm, "queries": len(X), "kd_us": round(kd, 2), "grids": rows})
        print(json.dumps(models[-1]), flush=True)
    if a.out:
        write_json(a.out, {"dataset": str(a.dataset), "images": a.images, "models": models})


if __name__ == "__main__":
    main()
