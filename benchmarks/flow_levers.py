"""Collect the flow-lever screen (docs/training.md#levers-for-the-flow-alone-screened-at-1000-steps) into one JSON.

Each lever is a run directory made by copying one encoder run and training its flow phase
(``flose train --phase flow --steps-flow 1000 ...``), then measured with ``benchmarks.eval_model`` (``--out
RUN/eval_model.json``) and ``benchmarks.bench_hypotheses --steps 10 --hypotheses 1`` on the synthetic split
(``--out RUN/bh_synthetic``) and the held-out split (``--out RUN/bh_heldout``)::

    python -m benchmarks.flow_levers --runs runs/L0_base runs/L1_logit ... --out benchmarks/results/flow_levers.json

Per run: its flow settings, steps, training minutes, the held-out CFM loss (every validation and the final one),
the flow alone at K = 1 and 10 (median error in diameters, share of points within 10 % of the diameter) and the
paper setting's AR (K = 10, one sample, ICP fitness, no refinement) on both splits.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

PAPER_SETTING = "K=10 H=1 fitness"
TRAIN_KEYS = ("time_dist", "rot_curriculum", "batch_size", "micro_batch", "steps_flow", "lr_flow", "seed")


def _ar(path: Path) -> float | None:
    """AR of the paper setting in a bench_hypotheses report (None when it is missing)."""
    f = path / "bench_hypotheses_synthetic.json"
    if not f.is_file():
        return None
    return json.loads(f.read_text())["synthetic"][PAPER_SETTING]["bop19_average_recall"]


def collect(run: Path) -> dict:
    """The measures of one lever run (see the module docstring); missing measures are None."""
    cfg = json.loads((run / "config.json").read_text())
    rep = json.loads((run / "train_report.json").read_text())["flow"]
    with open(run / "metrics_flow.csv", newline="") as fh:
        val = {int(r["step"]): float(r["val_loss"]) for r in csv.DictReader(fh) if r.get("val_loss")}
    out = {"run": str(run), "settings": {k: cfg["train"].get(k) for k in TRAIN_KEYS},
           "steps": rep["steps"], "minutes": round(rep["elapsed_s"] / 60, 2),
           "seconds_per_step": round(rep["elapsed_s"] / max(1, rep["steps"]), 3),
           "samples_seen": rep["steps"] * cfg["train"]["batch_size"],
           "val_loss_by_step": val, "val_loss_final": rep["final_val"].get("val_loss")}
    em = run / "eval_model.json"
    if em.is_file():
        ho = json.loads(em.read_text())["held_out"]
        for K in (1, 10):
            if f"K={K}" in ho:
                out[f"K{K}_median_err_diam"] = ho[f"K={K}"]["median_err_diam"]
                out[f"K{K}_within_10pct"] = ho[f"K={K}"]["inlier_ratio"]["10%"]
        out["mean_baseline_median_err_diam"] = ho["mean_baseline"]["median_err_diam"]
    out["paper_setting_ar_synthetic"] = _ar(run / "bh_synthetic")
    out["paper_setting_ar_heldout"] = _ar(run / "bh_heldout")
    return out


def _f(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def markdown(res: dict) -> str:
    """The docs' table: one row per lever."""
    rows = ["| lever | settings | steps x batch | minutes | held-out CFM loss (u-shaped t) | K = 1 median error / within 10 % "
            "| K = 10 median error / within 10 % | paper setting AR synthetic / held out |",
            "|---|---|---|---|---|---|---|---|"]
    for name, r in res.items():
        st = r["settings"]
        setting = f"t {st['time_dist']}" + (f", curriculum {st['rot_curriculum']:g}" if st["rot_curriculum"] else "")
        pct = lambda v: "-" if v is None else f"{100 * v:.1f} %"  # noqa: E731
        rows.append(f"| {name} | {setting} | {r['steps']} x {st['batch_size']} | {r['minutes']:.1f} | "
                    f"{_f(r['val_loss_final'], '.3f')} | {_f(r.get('K1_median_err_diam'), '.3f')} / "
                    f"{pct(r.get('K1_within_10pct'))} | {_f(r.get('K10_median_err_diam'), '.3f')} / "
                    f"{pct(r.get('K10_within_10pct'))} | {_f(r['paper_setting_ar_synthetic'], '.3f')} / "
                    f"{_f(r['paper_setting_ar_heldout'], '.3f')} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/flow_levers.json"))
    a = ap.parse_args()
    res = {r.name: collect(r) for r in a.runs if (r / "train_report.json").is_file()}
    a.out.write_text(json.dumps(res, indent=1))
    print(markdown(res))


if __name__ == "__main__":
    main()
