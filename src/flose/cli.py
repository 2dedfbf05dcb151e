"""The ``flose`` command: thin wrappers that parse arguments, call the library, print and write.

User mistakes (FloseInputError) print one line and exit with status 2; no traceback.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from flose.checkpoint import export_checkpoint
from flose.config import FloseConfig
from flose.demo import run_demo
from flose.errors import FloseInputError
from flose.eval.evaluate import evaluate_results, print_scores
from flose.geometry.render import Renderer
from flose.inference.estimator import PoseEstimator
from flose.inference.runners import predict_dataset, predict_example
from flose.io.bop import BopDataset, read_results_csv
from flose.io.check import check_dataset
from flose.io.files import write_json, write_png
from flose.synth import SynthConfig, generate_dataset
from flose.training import train as run_train
from flose.viz import overlay_poses, side_by_side

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Flose: 6D object pose estimation by conditional flow matching, with BOP tools.")


def _console():
    from rich.console import Console

    return Console()


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="output dataset folder"),
    models: Optional[Path] = typer.Option(None, "--models", help="BOP models folder (obj_*.ply in mm); default: built-in objects"),
    scenes: int = typer.Option(2, "--scenes", help="scenes per split"),
    images_per_scene: int = typer.Option(5, "--images-per-scene"),
    seed: int = typer.Option(0, "--seed"),
    splits: str = typer.Option("train_pbr,test", "--splits", help="comma-separated split names"),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace existing split folders"),
):
    """Write a complete synthetic BOP dataset (train_pbr-like and test splits)."""
    cfg = SynthConfig(width=width, height=height)
    stats = generate_dataset(out, models_dir=models, scenes=scenes, images_per_scene=images_per_scene, seed=seed,
                             splits=tuple(s for s in splits.split(",") if s), config=cfg, overwrite=overwrite)
    c = _console()
    for split, s in stats.get("splits", {}).items():
        c.print(f"{split}: {s['images']} images in {s['seconds']:.1f} s ({s['images_per_second']:.2f} images/s)")
    c.print(f"dataset written to {out}")


@app.command()
def evaluate(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder"),
    results: Path = typer.Option(..., "--results", help="BOP results CSV"),
    split: str = typer.Option("test", "--split"),
    out: Optional[Path] = typer.Option(None, "--out", help="scores JSON to write"),
    targets: str = typer.Option("test_targets_bop19.json", "--targets", help="targets file name in the dataset root"),
):
    """Score a results CSV with the BOP 2019 protocol (VSD, MSSD, MSPD, AR)."""
    t0 = time.perf_counter()
    scores = evaluate_results(dataset, split, results, targets_filename=targets, progress=True)
    scores["eval_seconds"] = time.perf_counter() - t0
    print_scores(scores, _console())
    if out is not None:
        write_json(out, scores)
        _console().print(f"scores written to {out}")


@app.command()
def check(
    dataset: Path = typer.Argument(..., help="BOP dataset folder"),
    results: Optional[Path] = typer.Option(None, "--results", help="also validate this results CSV"),
    split: Optional[str] = typer.Option(None, "--split", help="split(s) to check, comma-separated (default: all)"),
    max_images: int = typer.Option(20, "--max-images", help="images per split whose pixels are checked (0 = all)"),
):
    """Validate a BOP dataset (files, keys, units, K) and optionally a results CSV."""
    rep = check_dataset(dataset, splits=split.split(",") if split else None, results=results,
                        max_images=max_images or None)
    c = _console()
    from rich.text import Text

    for w in rep.warnings:
        c.print(Text.assemble(("warning", "yellow"), ": ", w), highlight=False, soft_wrap=True)
    for p in rep.problems:
        c.print(Text.assemble(("problem", "red"), ": ", p), highlight=False, soft_wrap=True)
    summary = ", ".join(f"{v} {k}" for k, v in rep.checked.items())
    if rep.ok:
        c.print(f"[green]OK[/]: {summary}; {len(rep.warnings)} warnings")
    else:
        c.print(f"[red]{len(rep.problems)} problems[/] ({summary})")
        raise typer.Exit(1)


@app.command()
def show(
    dataset: Path = typer.Option(..., "--dataset"),
    scene: int = typer.Option(..., "--scene"),
    image: int = typer.Option(..., "--image"),
    out: Path = typer.Option(..., "--out", help="PNG to write"),
    split: str = typer.Option("test", "--split"),
    results: Optional[Path] = typer.Option(None, "--results", help="overlay these estimates instead of the GT"),
    both: bool = typer.Option(False, "--both", help="GT and estimates side by side"),
):
    """Write a PNG of one image with GT (or estimated) poses overlaid."""
    ds = BopDataset(dataset)
    fr = ds.frame(split, scene, image)
    gt_poses = [(g.obj_id, g.R, g.t, None) for g in fr.gts]
    est_poses = []
    if results is not None:
        est_poses = [(e.obj_id, e.R, e.t, None) for e in read_results_csv(results) if e.scene_id == scene and e.im_id == image]
    oids = {p[0] for p in gt_poses + est_poses}
    rend = Renderer([ds.model(o) for o in sorted(oids)])
    K = fr.camera.K
    if results is None:
        img = overlay_poses(fr.rgb, fr.depth, K, gt_poses, rend)
    elif both:
        img = side_by_side(overlay_poses(fr.rgb, fr.depth, K, gt_poses, rend), overlay_poses(fr.rgb, fr.depth, K, est_poses, rend))
    else:
        img = overlay_poses(fr.rgb, fr.depth, K, est_poses, rend)
    write_png(out, img)
    _console().print(f"overlay written to {out} ({len(gt_poses)} GT, {len(est_poses)} estimates)")


@app.command()
def train(
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (train on synthetic renders, e.g. train_pbr)"),
    out: Path = typer.Option(..., "--out", help="run directory (weights, config, PCA basis, cached features, logs)"),
    split: str = typer.Option("train_pbr", "--split"),
    preset: str = typer.Option("cpu", "--preset", help="cpu | paper | tiny"),
    phase: Optional[str] = typer.Option(None, "--phase", help="encoder | flow (default: both, encoder first)"),
    max_minutes: Optional[float] = typer.Option(None, "--max-minutes", help="time budget of the whole run (encoder 45 % with --preset cpu, 30 % with paper; the rest flow); "
                                                "the learning-rate schedules are fitted to it"),
    resume: bool = typer.Option(False, "--resume", help="continue from RUN_DIR/train_state"),
    init: Optional[Path] = typer.Option(None, "--init", help="initialise from a run dir / safetensors (by name, matching shapes)"),
    steps_encoder: Optional[int] = typer.Option(None, "--steps-encoder"),
    steps_flow: Optional[int] = typer.Option(None, "--steps-flow"),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", help="samples per optimiser step over all devices"),
    micro_batch: Optional[int] = typer.Option(None, "--micro-batch", help="samples per device per forward pass"),
    points: Optional[int] = typer.Option(None, "--points", help="target/query points per training sample N (default: the preset's)"),
    appearance: Optional[str] = typer.Option(None, "--appearance", help="appearance backend spec (xfeat, rgb, dinov2:/path, ...)"),
    no_appearance: bool = typer.Option(False, "--no-appearance", help="ablation: overlap features only"),
    no_overlap: bool = typer.Option(False, "--no-overlap", help="ablation: appearance features only"),
    match_weight: Optional[float] = typer.Option(None, "--match-weight", help="weight of the encoder's correspondence "
                                                 "(InfoNCE) term next to the overlap BCE; 0 = the paper's BCE only"),
    seed: Optional[int] = typer.Option(None, "--seed"),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads (1 is fastest on a busy machine)"),
    stop_at_step: Optional[int] = typer.Option(None, "--stop-at-step", help="stop the phase after this optimiser step "
                                               "(the schedule still spans --steps-*): reproduces a budget-stopped run"),
):
    """Train the overlap encoder (phase 1) and the flow model (phase 2); one loop for CPU, GPU and torchrun DDP."""
    from dataclasses import replace

    if threads:
        import torch

        torch.set_num_threads(threads)
    cfg = FloseConfig.preset_config(preset)
    tr = cfg.train
    for name, val in (("steps_encoder", steps_encoder), ("steps_flow", steps_flow), ("batch_size", batch_size),
                      ("micro_batch", micro_batch), ("seed", seed)):
        if val is not None:
            tr = replace(tr, **{name: val})
    kw = {"train": tr}
    if points is not None:
        if points < 16:
            raise FloseInputError(None, f"--points {points} is too few", "use at least 16 points per training sample")
        kw["n_points"] = points
    if appearance:
        kw["appearance"] = appearance
    if no_appearance:
        kw["use_appearance"] = False
    if no_overlap:
        kw["use_overlap"] = False
    if match_weight is not None:
        if match_weight < 0:
            raise FloseInputError(None, f"--match-weight {match_weight} is negative", "use 0 (off) or a positive weight")
        kw["encoder"] = replace(cfg.encoder, match_weight=match_weight)
    cfg = replace(cfg, **kw)
    # on --resume the run's saved config wins, except explicit schedule lengths (continue a finished run longer)
    resume_steps = {k: v for k, v in (("steps_encoder", steps_encoder), ("steps_flow", steps_flow)) if v is not None}
    rep = run_train(cfg, dataset, split, out, phase=phase, max_minutes=max_minutes, resume=resume, init=init,
                    stop_at_step=stop_at_step, resume_steps=resume_steps if resume else None)
    c = _console()
    for ph in ("encoder", "flow"):
        r = rep.get(ph)
        if r and "steps" in r:
            v = r.get("final_val", {})
            extra = f", held-out F1 {v['val_f1']:.3f}" if "val_f1" in v else (f", held-out loss {v['val_loss']:.4f}" if "val_loss" in v else "")
            c.print(f"{ph}: {r['steps']}/{r['total_steps']} steps in {r['elapsed_s'] / 60:.1f} min{extra}"
                    + (" (stopped by the time budget)" if r["stopped_by_budget"] else ""))
    c.print(f"run directory: {out}")


@app.command()
def predict(
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="BOP dataset folder (with --out FILE.csv)"),
    split: str = typer.Option("test", "--split"),
    input_dir: Optional[Path] = typer.Option(None, "--input", help="example folder: rgb.png depth.png camera.json model.ply mask.png"),
    out: Path = typer.Option(..., "--out", help="results CSV (with --dataset) or output folder (with --input)"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="run directory of `flose train` (default: the packaged model)"),
    masks: str = typer.Option("gt", "--masks", help="gt (mask_visib) | detections"),
    detections: Optional[Path] = typer.Option(None, "--detections", help="BOP detections JSON (COCO RLE masks)"),
    targets: str = typer.Option("test_targets_bop19.json", "--targets"),
    steps: int = typer.Option(10, "--steps", help="Euler steps K"),
    solver: str = typer.Option("ransac+icp", "--solver", help="svd | svd+icp | ransac | ransac+icp | fpfh+icp | ..."),
    hypotheses: int = typer.Option(1, "--hypotheses", help="flow samples per object (1 = the paper); --select picks one"),
    select: str = typer.Option("fitness", "--select", help="fitness (ICP fitness, the paper's criterion) | depth (rendered model vs observed depth) | depth+appearance (and the texture under the pose)"),
    points: Optional[int] = typer.Option(None, "--points", help="target/query points per flow sample (default: the checkpoint's N; fewer = faster)"),
    refine: int = typer.Option(0, "--refine", help="refine the best R hypotheses (and their turns) on the dense cloud, choose again (0 = off, the paper)"),
    flips: bool = typer.Option(True, "--flips/--no-flips", help="with --refine: also try each refined hypothesis turned 180 deg about the model's axes"),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="skip images already in FILE.csv.partial.jsonl"),
    max_images: Optional[int] = typer.Option(None, "--max-images"),
    overlays: Optional[Path] = typer.Option(None, "--overlays", help="folder for one overlay PNG per image"),
    allow_unseen: bool = typer.Option(False, "--allow-unseen", help="run on meshes the checkpoint was not trained on"),
    threads: Optional[int] = typer.Option(None, "--threads"),
    device: str = typer.Option("cpu", "--device"),
):
    """Estimate poses: a BOP split -> results CSV (`flose evaluate` scores it), or one example folder -> pose JSON."""
    if (dataset is None) == (input_dir is None):
        raise FloseInputError(None, "pass exactly one of --dataset and --input", "--dataset DIR --out FILE.csv, or --input DIR --out OUT_DIR")
    est = PoseEstimator(checkpoint, steps=steps, solver=solver, hypotheses=hypotheses, select=select, device=device, threads=threads,
                        allow_unseen=allow_unseen, points=points, refine=refine, flips=flips)
    c = _console()
    if input_dir is not None:
        e = predict_example(est, input_dir, out)
        c.print(f"pose ({'ok' if e.ok else 'FAILED: ' + e.message}): score {e.score:.3f}, t = {np.round(e.t, 1).tolist()} mm")
        c.print("seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in e.times.items()))
        c.print(f"wrote {out}/pose.json, overlay.png, scene.ply")
        return
    summary = predict_dataset(est, dataset, split, out, masks=masks, detections=detections, targets_filename=targets,
                              resume=resume, max_images=max_images, overlays_dir=overlays)
    write_json(Path(str(out) + ".summary.json"), summary)
    m = summary["mean_seconds_per_object"]
    c.print(f"{summary['estimates']} estimates on {summary['images']} images ({summary['resumed_images']} resumed, "
            f"{summary['failed']} failed) -> {out}")
    c.print("mean seconds per object: " + ", ".join(f"{k} {v:.3f}" for k, v in m.items()))


@app.command()
def export(
    run: Path = typer.Option(..., "--run", help="run directory of `flose train`"),
    out: Path = typer.Option(..., "--out", help="folder for the inference-only checkpoint"),
    fp32: bool = typer.Option(False, "--fp32", help="keep float32 weights (default: float16, half the size)"),
):
    """Write an inference-only checkpoint (weights, config, PCA basis, object fingerprints) from a run."""
    sizes = export_checkpoint(run, out, half=not fp32)
    _console().print(f"exported to {out}: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sizes.items()))


@app.command()
def demo(
    out: Path = typer.Option(Path("flose_demo"), "--out", help="working folder"),
    seed: int = typer.Option(0, "--seed"),
    scenes: int = typer.Option(3, "--scenes"),
    images_per_scene: int = typer.Option(5, "--images-per-scene"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="default: the packaged model"),
    steps: int = typer.Option(2, "--steps", help="Euler steps K"),
    hypotheses: int = typer.Option(16, "--hypotheses", help="flow samples per object (1 = the paper)"),
    select: str = typer.Option("depth+appearance", "--select", help="fitness | depth | depth+appearance: how one of the hypotheses is kept"),
    points: Optional[int] = typer.Option(128, "--points", help="target/query points per flow sample (the packaged checkpoint's N is 256)"),
    refine: int = typer.Option(4, "--refine", help="refine the best R hypotheses (and their turns) on the dense cloud, choose again (0 = off)"),
    paper: bool = typer.Option(False, "--paper", help="the paper's inference instead: K = 10, one sample, ICP fitness, no refinement, the checkpoint's N"),
    flips: bool = typer.Option(True, "--flips/--no-flips", help="with --refine: also try the refined hypotheses turned 180 deg"),
    real: Path = typer.Option(Path("../shared/data/real"), "--real", help="folder with the real lmo/ and tyol/ test sets"),
    threads: Optional[int] = typer.Option(None, "--threads"),
):
    """The embedded default: poses on a synthetic test split and the real LM-O / TYO-L images, AR and stage times.

    Defaults: the most accurate setting measured for the packaged checkpoint (README, "Dense refinement and turned
    hypotheses"); --paper runs the paper's inference settings."""
    if paper:
        steps, hypotheses, select, points, refine = 10, 1, "fitness", None, 0

    run_demo(out, seed=seed, scenes=scenes, images_per_scene=images_per_scene, console=_console(),
             checkpoint=checkpoint, steps=steps, real_root=real, threads=threads, hypotheses=hypotheses, select=select,
             points=points, refine=refine, flips=flips)


def main(argv: list[str] | None = None) -> int:
    try:
        rc = app(args=argv, standalone_mode=False)
        if isinstance(rc, int):
            return rc
    except FloseInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except typer.Exit as exc:
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # click usage errors
        usage, abort = _click_exception_types()
        if isinstance(exc, usage):
            exc.show()
            return exc.exit_code
        if isinstance(exc, abort):
            return 1
        raise
    return 0


def _click_exception_types() -> tuple[tuple[type, ...], tuple[type, ...]]:
    """Usage-error and abort classes of click and of the copy of click that typer >= 0.24 carries
    (``typer._click``: its exceptions are not click's, so both are caught)."""
    import click.exceptions as ce

    usage, abort = [ce.ClickException], [ce.Abort]
    try:
        import typer._click.exceptions as te

        usage.append(te.ClickException)
    except ImportError:  # older typer: click itself
        pass
    if hasattr(typer, "Abort"):
        abort.append(typer.Abort)
    return tuple(usage), tuple(abort)


if __name__ == "__main__":
    sys.exit(main())
