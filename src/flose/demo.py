"""The embedded default run (``flose demo``): no downloads, a few minutes on a 2-core CPU.

1. ``flose synth`` a small test split of the built-in objects (a seed the training data never used);
2. estimate every target with the packaged checkpoint (:data:`flose.inference.estimator.DEFAULT_CHECKPOINT`; GT
   ``mask_visib`` masks), write the BOP results CSV, score it with the BOP 2019 protocol, print AR and the
   per-stage seconds per object, write overlays;
3. the same on the real images in ``../shared/data/real/`` when present (LM-O object 5, the TYO-L basket):
   AR and the MSSD error in diameters.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from flose.errors import FloseInputError
from flose.eval.evaluate import evaluate_results, print_scores
from flose.inference.estimator import PoseEstimator
from flose.inference.runners import predict_dataset
from flose.io.bop import BopDataset
from flose.io.files import write_json
from flose.synth import generate_dataset

REAL_SETS = {"lmo": "real LM-O image, object 5 (can)", "tyol": "real TYO-L-like image, object 19 (basket)"}


def _stage_line(m: dict) -> str:
    keys = ("lift", "appearance", "encoder", "flow", "solver", "verify", "total")
    return ", ".join(f"{k} {m.get(k, 0.0):.3f}" for k in keys)


def _run_split(c, est, data: Path, out: Path, name: str, overlays: bool = True) -> dict:
    csv = out / f"flose_{name}-test.csv"
    summary = predict_dataset(est, data, "test", csv, progress=False, resume=False,
                              overlays_dir=(out / f"overlays_{name}") if overlays else None)
    scores = evaluate_results(data, "test", csv, progress=False, return_details=True)
    print_scores(scores, c)
    det = scores.pop("details")
    info = BopDataset(data).models_info
    best: dict = {}  # per estimate: the error against its closest GT instance of the same object
    for d in det:
        if d.get("mssd") is not None:
            k = (d["scene_id"], d["im_id"], d["obj_id"], d["est_id"])
            best[k] = min(best.get(k, np.inf), d["mssd"] / info[d["obj_id"]].diameter)
    mssd_d = list(best.values())
    res = {"summary": summary, "scores": scores,
           "median_mssd_over_diameter": float(np.median(mssd_d)) if mssd_d else None}
    write_json(out / f"scores_{name}.json", res)
    c.print(f"{summary['estimates']} estimates, {summary['mean_seconds_per_image']:.2f} s per image; "
            f"seconds per object: {_stage_line(summary['mean_seconds_per_object'])}")
    if mssd_d:
        c.print(f"MSSD error / diameter: median {np.median(mssd_d):.3f}, per estimate {np.round(mssd_d, 3).tolist()[:12]}")
    return res


def run_demo(out: Path, seed: int = 0, scenes: int = 3, images_per_scene: int = 5, console=None,
             checkpoint: Path | None = None, steps: int = 10, real_root: Path | None = Path("../shared/data/real"),
             threads: int | None = None, hypotheses: int = 1, select: str = "fitness", points: int | None = None,
             refine: int = 0, flips: bool = True) -> dict:
    from rich.console import Console

    c = console or Console()
    out = Path(out)
    t0 = time.perf_counter()
    est = PoseEstimator(checkpoint, steps=steps, threads=threads, hypotheses=hypotheses, select=select, points=points,
                        refine=refine, flips=flips)
    c.print(f"checkpoint: {est.run_dir} (K = {steps} Euler steps, N = {est.n_points} points, solver {est.solver}"
            + (f", {hypotheses} hypotheses per object, select by {select}" if hypotheses > 1 else "")
            + (f", best {refine} refined{' with turns' if flips else ''} on the dense cloud" if refine else "") + ")")
    data = out / "synth"
    c.rule("1. synthetic BOP test split (built-in objects)")
    stats = generate_dataset(data, scenes=scenes, images_per_scene=images_per_scene, seed=1000 + seed, splits=("test",),
                             overwrite=True)
    s = stats["splits"]["test"]
    c.print(f"test split: {s['images']} images in {s['seconds']:.1f} s -> {data}")
    c.rule("2. Flose on the synthetic test split (GT visible masks)")
    report = {"synthetic": _run_split(c, est, data, out, "synth")}
    real_root = Path(real_root) if real_root is not None else None
    for k, (name, label) in enumerate(REAL_SETS.items()):
        d = real_root / name if real_root is not None else None
        c.rule(f"{3 + k}. {label}")
        if d is None or not (d / "test").is_dir():
            c.print(f"[yellow]skipped: {d} not found (the real test images come with ../shared/; see the README)[/yellow]")
            continue
        try:
            report[name] = _run_split(c, est, d, out, name)
        except Exception as exc:  # noqa: BLE001 - the demo reports and goes on

            if not isinstance(exc, FloseInputError):
                raise
            c.print(f"[red]{exc}[/red]")
    total = time.perf_counter() - t0
    report["total_seconds"] = total
    report["settings"] = {"checkpoint": str(est.run_dir), "steps": steps, "solver": est.solver, "hypotheses": hypotheses,
                          "select": select, "points": est.n_points, "refine": refine, "flips": flips,
                          "threads": threads}

    write_json(out / "demo_report.json", report)
    c.print(f"demo total {total:.1f} s; overlays in {out}/overlays_*/, report {out / 'demo_report.json'}")
    flags = (f"--steps {steps} --hypotheses {hypotheses} --select {select}" + (f" --points {points}" if points else "")
             + (f" --refine {refine}" + ("" if flips else " --no-flips") if refine else ""))
    c.print(f"the same settings on your data: flose predict --dataset DIR --out FILE.csv {flags}")
    if hypotheses == 1 and not refine:
        c.print("more accurate with this checkpoint (synthetic AR 0.21 -> 0.96, the real LM-O and TYO-L objects posed right; "
                "README, 'Appearance check'): flose demo (without --paper)")
    return report
