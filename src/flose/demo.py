"""The embedded default run (``flose demo``): no downloads, a few minutes on a laptop CPU.

1. ``flose synth`` a small test split of the built-in objects (a seed the training data never used);
2. estimate every target with the packaged checkpoint (GT ``mask_visib`` masks), write the BOP results CSV, score
   it with the BOP 2019 protocol, print AR and the per-stage seconds per object, write labelled overlays;
3. the real LM-O image that ships with the package (``lmo_can``): the pose, its status, and its error against the
   ground truth (rotation, translation, MSSD in diameters);
4. with ``real_root``: the same as 2. on each BOP-format set under it (e.g. ``lmo/``, ``tyol/``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from flose.eval.evaluate import evaluate_results, print_scores
from flose.eval.metrics import mssd
from flose.geometry.rigid import rotation_angle_deg
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator
from flose.inference.dataset import predict_dataset
from flose.inference.example import EXAMPLES_DIR, predict_example
from flose.io.bop import BopDataset
from flose.io.files import write_json
from flose.io.mesh import load_mesh
from flose.synth import generate_dataset

#: The bundled real image (see its README for the source and licence).
REAL_EXAMPLE = "lmo_can"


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
    c.print(f"{summary['estimates']} estimates ({summary['low_confidence']} low-confidence, {summary['failed']} failed), "
            f"{summary['mean_seconds_per_image']:.2f} s per image; seconds per object: "
            f"{_stage_line(summary['mean_seconds_per_object'])}")
    if mssd_d:
        c.print(f"MSSD error / diameter: median {np.median(mssd_d):.3f}, per estimate {np.round(mssd_d, 3).tolist()[:12]}")
    return res


def _run_example(c, est, name: str, out: Path) -> dict:
    """One bundled example folder: the pose and its error against the ``gt_for_reference`` of its object.json."""
    folder = EXAMPLES_DIR / name
    e = predict_example(est, folder, out)
    gt = json.loads((folder / "object.json").read_text())["gt_for_reference"]
    R_gt, t_gt = np.asarray(gt["R"]).reshape(3, 3), np.asarray(gt["t"])
    obj = json.loads((folder / "object.json").read_text())
    pts = load_mesh(folder / "model.ply").vertices
    err = mssd(e.R, e.t, R_gt, t_gt, pts, np.eye(3)[None], np.zeros((1, 3))) / float(obj["diameter"])
    res = {"status": e.status, "score": e.score, "rotation_error_deg": rotation_angle_deg(e.R, R_gt),
           "translation_error_mm": float(np.linalg.norm(e.t - t_gt)), "mssd_over_diameter": float(err),
           "seconds": e.times.get("total")}
    c.print(f"pose ({e.status}): score {e.score:.3f}; error vs ground truth: rotation {res['rotation_error_deg']:.2f} deg, "
            f"translation {res['translation_error_mm']:.1f} mm, MSSD {err:.3f} of the diameter "
            f"({'correct' if err <= 0.1 else 'wrong'} at the BOP 0.1-diameter threshold); {res['seconds']:.2f} s")
    c.print(f"wrote {out}/pose.json, overlay.png, scene.ply")
    return res


def run_demo(out: Path, config: InferenceConfig | None = None, seed: int = 0, scenes: int = 3, images_per_scene: int = 5,
             console=None, checkpoint: Path | None = None, real_root: Path | None = None) -> dict:
    """Run the demo into ``out``; returns (and writes to ``out/demo_report.json``) every number it printed."""
    from rich.console import Console  # only for printing

    c = console or Console()
    out = Path(out)
    cfg = config if config is not None else InferenceConfig()
    t0 = time.perf_counter()
    est = PoseEstimator(checkpoint, cfg)
    name = cfg.matching_preset()
    c.print(f"checkpoint: {est.run_dir}; inference {name + ' preset' if name else 'settings'}: {cfg.summary()}")
    data = out / "synth"
    c.rule("1. synthetic BOP test split (built-in objects)")
    stats = generate_dataset(data, scenes=scenes, images_per_scene=images_per_scene, seed=1000 + seed, splits=("test",),
                             overwrite=True)
    s = stats["splits"]["test"]
    c.print(f"test split: {s['images']} images in {s['seconds']:.1f} s -> {data}")
    c.rule("2. Flose on the synthetic test split (GT visible masks)")
    report = {"synthetic": _run_split(c, est, data, out, "synth")}
    c.rule(f"3. a real image: LM-O object 5 (can), bundled as the example {REAL_EXAMPLE!r}")
    report["real_example"] = _run_example(c, est, REAL_EXAMPLE, out / REAL_EXAMPLE)
    if real_root is not None:
        for k, d in enumerate(sorted(p for p in Path(real_root).iterdir() if (p / "test").is_dir())):
            c.rule(f"{4 + k}. BOP set {d.name} ({d})")
            report[d.name] = _run_split(c, est, d, out, d.name)
    total = time.perf_counter() - t0
    report["total_seconds"] = total
    report["settings"] = {"checkpoint": str(est.run_dir), "preset": name, "inference_config": cfg.to_dict(),
                          "points": est.n_points}
    write_json(out / "demo_report.json", report)
    c.print(f"demo total {total:.1f} s; overlays in {out}/overlays_*/ and {out}/{REAL_EXAMPLE}/, report {out / 'demo_report.json'}")
    c.print(f"the same settings on your data: flose predict --dataset DIR --out FILE.csv{'' if name == 'accurate' else ' --preset ' + str(name)}"
            "  (presets: accurate, paper, fast; docs/results.md compares them)")
    return report
