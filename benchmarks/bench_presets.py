"""AR and seconds per object of inference settings on BOP splits: the presets, or candidate settings.

    python -m benchmarks.bench_presets --dataset DIR [--dataset DIR2 ...] [--presets accurate,paper,fast]
        [--candidate "steps=2,hypotheses=8,refine=2" ...] [--threads 1] --out FILE.json

Each setting runs `predict_dataset` (GT visible masks) and `evaluate_results` on every dataset; the JSON holds AR,
AR_MSSD, AR per object, counts (failed, low-confidence), the mean seconds per object per stage, and the confidence tally: per
estimate its score and whether it is correct (MSSD <= 0.1 of the diameter against the closest GT of its object),
and for each threshold how many estimates it flags and how many of those are wrong. Timings are only comparable
within one run (same machine, same load): compare them as ratios to the first setting.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import make_estimator
from flose.eval.evaluate import evaluate_results
from flose.inference.config import InferenceConfig
from flose.inference.dataset import predict_dataset
from flose.io.bop import BopDataset
from flose.io.files import write_json

THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7)


def confidence_tally(dataset: Path, csv_path: Path, details: list) -> dict:
    """Per estimate (score, correct at MSSD <= 0.1 diameter); per threshold: flagged, wrong among flagged, wrong
    and not flagged."""
    info = BopDataset(dataset).models_info
    best: dict = {}
    for d in details:
        if d.get("mssd") is not None:
            k = (d["scene_id"], d["im_id"], d["obj_id"], d["est_id"])
            best[k] = min(best.get(k, np.inf), d["mssd"] / info[d["obj_id"]].diameter)
    count: dict = {}
    pts = []
    for r in list(csv.reader(open(csv_path)))[1:]:
        key = (int(r[0]), int(r[1]), int(r[2]))
        i = count.get(key, 0)
        count[key] = i + 1
        if (*key, i) in best:
            pts.append((float(r[3]), best[(*key, i)] <= 0.1))
    s = np.array([p[0] for p in pts])
    good = np.array([p[1] for p in pts], dtype=bool)
    out = {"estimates": len(pts), "correct": int(good.sum()), "thresholds": {}}
    for th in THRESHOLDS:
        flag = s < th
        out["thresholds"][str(th)] = {"flagged": int(flag.sum()), "wrong_flagged": int((flag & ~good).sum()),
                                      "wrong_not_flagged": int((~flag & ~good).sum()),
                                      "correct_flagged": int((flag & good).sum())}
    return out


def parse_candidate(text: str) -> dict:
    """``"field=value,..."`` -> dict; integers, floats, True/False and None are converted, other values stay text."""
    out = {}
    for kv in filter(None, text.split(",")):
        k, v = kv.split("=")
        if v in ("True", "False", "None"):
            out[k] = {"True": True, "False": False, "None": None}[v]
        elif v.lstrip("-").isdigit():
            out[k] = int(v)
        else:
            try:
                out[k] = float(v) if k != "base" else v
            except ValueError:
                out[k] = v
    return out


def setting_from_spec(text: str, threads: int | None = 1) -> InferenceConfig:
    """An :class:`InferenceConfig` from ``"base=PRESET,field=value,solver.field=value,..."`` (base: accurate);
    ``solver.X`` sets ``SolverParams.X`` of the base preset's solver settings."""
    kw = parse_candidate(text)
    base = kw.pop("base", "accurate")
    solver = {k.split(".", 1)[1]: kw.pop(k) for k in [k for k in kw if k.startswith("solver.")]}
    cfg = InferenceConfig.preset(base, threads=threads, **kw)
    return cfg.replace(solver_params=cfg.solver_params.replace(**solver)) if solver else cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", action="append", required=True, type=Path)
    ap.add_argument("--presets", default="accurate,paper,fast")
    ap.add_argument("--candidate", action="append", default=[], help="base=PRESET,field=value,solver.field=value,... (base: accurate; solver.X: SolverParams.X)")
    ap.add_argument("--proposals", default="flow", help="comma list: flow | null (T turned by a random rotation: the "
                    "flow's margin over it is what it learned; tests/helpers/oracles.py)")
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--allow-unseen", action="store_true", help="score objects the checkpoint was not trained on "
                    "(e.g. the packaged model on the hard object 8 of `flose synth --builtin all`)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    settings = [(p, InferenceConfig.preset(p, threads=a.threads)) for p in filter(None, a.presets.split(","))]
    settings += [(c, setting_from_spec(c, a.threads)) for c in a.candidate]
    results = {"threads": a.threads, "datasets": [str(d) for d in a.dataset], "settings": []}
    runs = [(f"{n}+{kind}" if kind != "flow" else n, cfg, kind) for n, cfg in settings for kind in a.proposals.split(",")]
    for name, cfg, kind in runs:
        est = make_estimator(a.checkpoint, cfg, proposals=kind, allow_unseen=a.allow_unseen)
        row = {"name": name, "proposals": kind, "config": cfg.to_dict(), "datasets": {}}
        for d in a.dataset:
            out_csv = a.out.parent / f"{a.out.stem}_{name.replace('=', '').replace(',', '_').replace('+', '_')}_{d.name}.csv"
            t0 = time.perf_counter()
            s = predict_dataset(est, d, "test", out_csv, resume=False, progress=False)
            sc = evaluate_results(d, "test", out_csv, progress=False, return_details=True)
            row["datasets"][d.name] = {"ar": sc["bop19_average_recall"], "ar_mssd": sc["bop19_average_recall_mssd"],
                                       "estimates": s["estimates"], "failed": s["failed"],
                                       "low_confidence": s["low_confidence"], "wall_s": time.perf_counter() - t0,
                                       "per_object": {o: v["AR"] for o, v in sc["per_object"].items()},
                                       "seconds_per_object": s["mean_seconds_per_object"],
                                       "confidence": confidence_tally(d, out_csv, sc.pop("details"))}
            print(f"{name:40s} {d.name:12s} AR {sc['bop19_average_recall']:.3f} MSSD {sc['bop19_average_recall_mssd']:.3f} "
                  f"{s['mean_seconds_per_object']['total']:.3f} s/object", flush=True)
        results["settings"].append(row)
        write_json(a.out, results)


if __name__ == "__main__":
    main()
