"""The ``flose`` command: thin wrappers that parse arguments, call the library, print and write.

Exit codes: 0 done; 1 a check found problems; 2 a user mistake (one line: file, problem, fix; no traceback);
3 ``--input``: the pose is low-confidence; 4 ``--input``: no pose; 5 a dataset run finished with skipped or failed
items (listed in ``FILE.csv.skipped.jsonl``); 130 interrupted (rerun the same command to resume).
"""

from __future__ import annotations

import os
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
from flose.inference.config import PRESETS as INFERENCE_PRESETS
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator
from flose.inference.runners import (load_example, merge_results, parse_shard, predict_dataset, predict_example,
                                     shard_csv_path, shard_from_env)
from flose.io.bop import BopDataset, read_detections, read_results_csv
from flose.io.check import check_dataset
from flose.io.files import check_writable, write_json, write_png
from flose.synth import SynthConfig, generate_dataset
from flose.training import train as run_train
from flose.viz import caption, overlay_poses, side_by_side

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Flose: 6D object pose estimation by conditional flow matching, with BOP tools.")
_QUIET = {"on": False}
EXIT_LOW_CONFIDENCE, EXIT_FAILED, EXIT_SKIPS = 3, 4, 5


def _console():
    from rich.console import Console  # only for printing

    # under torchrun only rank 0 prints; piped output is not wrapped
    quiet = _QUIET["on"] or int(os.environ.get("RANK", "0")) != 0
    return Console(quiet=quiet, soft_wrap=not sys.stdout.isatty())


def _version(value: bool):
    if value:
        from importlib.metadata import version

        print(f"flose {version('flose')}")
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="print the version and exit"),
          quiet: bool = typer.Option(False, "--quiet", "-q", help="print only errors")):
    _QUIET["on"] = quiet


def _at_least(name: str, value, lo) -> None:
    """A numeric flag's lower bound (one-line error naming the flag)."""
    if value is not None and value < lo:
        raise FloseInputError(None, f"{name} {value} is below {lo}", f"pass {name} {lo} or more", field=name)


def _check_device(device: str | None) -> None:
    """--device: cpu, cuda or cuda:N, and CUDA only when torch sees a GPU (checked before any work)."""
    if device is None:
        return
    import torch  # only to see the devices

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise FloseInputError(None, f"unknown device {device!r}", "use cpu, cuda or cuda:N", field="--device") from None
    if dev.type not in ("cpu", "cuda"):
        raise FloseInputError(None, f"device {device!r} is not supported", "use cpu, cuda or cuda:N", field="--device")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FloseInputError(None, f"--device {device}: torch sees no CUDA GPU",
                              "use --device cpu, or install the CUDA build of torch (see the README)", field="--device")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise FloseInputError(None, f"--device {device}: only {torch.cuda.device_count()} CUDA devices",
                              "use cuda:0 .. cuda:N-1", field="--device")


def _check_out_folder(out: Path, what: str) -> None:
    """An output folder: not a file, not under a file, writable (before any work)."""
    if out.exists() and not out.is_dir():
        raise FloseInputError(out, f"{what} is a file", "pass a folder", field="--out")
    check_writable(out / ".flose-write-test", what)


def _check_checkpoint(checkpoint: Optional[Path]) -> None:
    if checkpoint is not None and not checkpoint.is_dir():
        raise FloseInputError(checkpoint, "checkpoint folder not found", "pass the --out folder of `flose train` or "
                              "`flose export`, or leave --checkpoint out for the packaged model", field="--checkpoint")


def inference_config(preset: str, **overrides) -> InferenceConfig:
    """The preset with the flags the user gave (None = not given) replaced; validated."""
    return InferenceConfig.preset(preset, **{k: v for k, v in overrides.items() if v is not None})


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
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted run with the same settings"),
):
    """Write a complete synthetic BOP dataset (train_pbr-like and test splits)."""
    for name, v in (("--width", width), ("--height", height)):
        if not 16 <= v <= 8192:
            raise FloseInputError(None, f"{name} {v} is outside 16..8192 pixels", f"pass {name} between 16 and 8192",
                                  field=name)
    _at_least("--scenes", scenes, 1)
    _at_least("--images-per-scene", images_per_scene, 1)
    if not [x for x in splits.split(",") if x.strip()]:
        raise FloseInputError(None, f"--splits {splits!r} names no split", "e.g. --splits train_pbr,test", field="--splits")
    if models is not None and not models.is_dir():
        raise FloseInputError(models, "models folder not found", "pass a BOP models folder (obj_XXXXXX.ply in mm)",
                              field="--models")
    _check_out_folder(out, "dataset folder")
    cfg = SynthConfig(width=width, height=height)
    stats = generate_dataset(out, models_dir=models, scenes=scenes, images_per_scene=images_per_scene, seed=seed,
                             splits=tuple(s for s in splits.split(",") if s), config=cfg, overwrite=overwrite,
                             resume=resume, progress=not _QUIET["on"])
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
    if out is not None:
        check_writable(out, "scores JSON")
    BopDataset(dataset).scene_ids(split)  # the dataset and split exist (before the progress bar)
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
    _at_least("--max-images", max_images, 0)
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
    check_writable(out, "overlay PNG")
    if results is not None:
        read_results_csv(results)  # a bad CSV is reported before the image is read
    ds = BopDataset(dataset)
    if scene not in ds.scene_ids(split):
        raise FloseInputError(ds.split_dir(split), f"scene {scene} not found", f"scenes here: {ds.scene_ids(split)}",
                              field="--scene")
    fr = ds.frame(split, scene, image)
    gt_poses = [(g.obj_id, g.R, g.t, None, f"GT obj {g.obj_id}") for g in fr.gts]
    est_poses = []
    if results is not None:
        est_poses = [(e.obj_id, e.R, e.t, None, f"obj {e.obj_id} {e.score:.2f}") for e in read_results_csv(results)
                     if e.scene_id == scene and e.im_id == image]
    oids = {p[0] for p in gt_poses + est_poses}
    rend = Renderer([ds.model(o) for o in sorted(oids)])
    K = fr.camera.K
    if results is None:
        img = overlay_poses(fr.rgb, fr.depth, K, gt_poses, rend)
    elif both:
        img = side_by_side(caption(overlay_poses(fr.rgb, fr.depth, K, gt_poses, rend), "ground truth"),
                           caption(overlay_poses(fr.rgb, fr.depth, K, est_poses, rend), f"estimates ({results.name})"))
    else:
        img = overlay_poses(fr.rgb, fr.depth, K, est_poses, rend)
    write_png(out, img)
    _console().print(f"overlay written to {out} ({len(gt_poses)} GT, {len(est_poses)} estimates)")


def _check_train_args(dataset, out, split, preset, phase, max_minutes, resume, init, steps_encoder, steps_flow,
                      batch_size, micro_batch, threads, stop_at_step, overwrite, amp, device=None) -> None:
    """Every flag and file of `flose train`, before any data preparation."""
    presets = FloseConfig.preset_names()
    if preset not in presets:
        raise FloseInputError(None, f"unknown preset {preset!r}", f"use one of {', '.join(presets)}", field="--preset")
    if phase not in (None, "encoder", "flow"):
        raise FloseInputError(None, f"unknown phase {phase!r}", "use --phase encoder or --phase flow", field="--phase")
    for name, v, lo in (("--steps-encoder", steps_encoder, 0), ("--steps-flow", steps_flow, 0), ("--batch-size", batch_size, 1),
                        ("--micro-batch", micro_batch, 1), ("--threads", threads, 1), ("--stop-at-step", stop_at_step, 1)):
        if v is not None and v < lo:
            raise FloseInputError(None, f"{name} {v} is below {lo}", f"pass {name} {lo} or more", field=name)
    if max_minutes is not None and not max_minutes > 0:
        raise FloseInputError(None, f"--max-minutes {max_minutes} is not positive", "pass a positive budget in minutes")
    if amp not in (None, "bf16", "fp32", "auto"):
        raise FloseInputError(None, f"unknown --amp {amp!r}", "use bf16, fp32 or auto")
    _check_device(device)
    _check_out_folder(out, "run directory")
    if init is not None and not init.exists():
        raise FloseInputError(init, "--init path not found", "pass a run directory or a .safetensors file")
    BopDataset(dataset).scene_ids(split)  # the dataset and split exist (one-line error otherwise)
    run_exists = (out / "config.json").is_file()
    if resume and not (out / "train_state").is_dir():
        raise FloseInputError(out, "--resume: no training state in this run directory", "drop --resume to start a new run")
    if phase == "flow" and not resume and not (out / "encoder.safetensors").is_file():
        raise FloseInputError(out / "encoder.safetensors", "--phase flow needs a trained encoder in the run directory",
                              "train it first: flose train --phase encoder --out RUN (or both phases without --phase)")
    if run_exists and not (resume or overwrite or phase == "flow"):
        raise FloseInputError(out, "a run already exists here", "pass --resume to continue it, --overwrite to replace it, "
                              "or another --out")
    if overwrite and run_exists:
        import shutil  # only to clear the old run

        for name in ("train_state", "encoder.safetensors", "flow.safetensors", "train_report.json"):
            q = out / name
            shutil.rmtree(q) if q.is_dir() else q.unlink(missing_ok=True)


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
    overwrite: bool = typer.Option(False, "--overwrite", help="train into an existing run directory from scratch"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda | cuda:N (default: cuda:LOCAL_RANK when available, else cpu)"),
    amp: Optional[str] = typer.Option(None, "--amp", help="bf16 | fp32 | auto (bf16 on CUDA)"),
    grad_checkpoint: Optional[bool] = typer.Option(None, "--grad-checkpoint/--no-grad-checkpoint", help="recompute the flow model's activations in the backward pass (less memory)"),
):
    """Train the overlap encoder (phase 1) and the flow model (phase 2); one loop for CPU, GPU and torchrun DDP."""
    from dataclasses import replace

    _check_train_args(dataset, out, split, preset, phase, max_minutes, resume, init, steps_encoder, steps_flow,
                      batch_size, micro_batch, threads, stop_at_step, overwrite, amp, device)
    if threads:
        import torch  # only to set the thread count

        torch.set_num_threads(threads)
    cfg = FloseConfig.preset_config(preset)
    tr = cfg.train
    for name, val in (("steps_encoder", steps_encoder), ("steps_flow", steps_flow), ("batch_size", batch_size),
                      ("micro_batch", micro_batch), ("seed", seed), ("amp", amp)):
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
    if grad_checkpoint is not None:
        kw["flow"] = replace(cfg.flow, grad_checkpoint=grad_checkpoint)
    cfg = replace(cfg, **kw)
    # on --resume the run's saved config wins, except explicit schedule lengths (continue a finished run longer)
    resume_steps = {k: v for k, v in (("steps_encoder", steps_encoder), ("steps_flow", steps_flow)) if v is not None}
    rep = run_train(cfg, dataset, split, out, phase=phase, max_minutes=max_minutes, resume=resume, init=init,
                    stop_at_step=stop_at_step, resume_steps=resume_steps if resume else None, device=device,
                    progress=not _QUIET["on"])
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
    input_dir: Optional[Path] = typer.Option(None, "--input", help="example folder: rgb.png depth.png camera.json model.ply mask.png (or a bundled name: lmo_can)"),
    out: Path = typer.Option(..., "--out", help="results CSV (with --dataset) or output folder (with --input)"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="run directory of `flose train` (default: the packaged model)"),
    preset: str = typer.Option("accurate", "--preset", help=f"inference preset: {' | '.join(INFERENCE_PRESETS)} (flags below override single fields)"),
    steps: Optional[int] = typer.Option(None, "--steps", help="Euler steps K"),
    hypotheses: Optional[int] = typer.Option(None, "--hypotheses", help="flow samples per object (1 = the paper)"),
    points: Optional[int] = typer.Option(None, "--points", help="target/query points per flow sample (fewer = faster)"),
    select: Optional[str] = typer.Option(None, "--select", help="fitness (the paper) | depth | depth+appearance: how one hypothesis is kept"),
    refine: Optional[int] = typer.Option(None, "--refine", help="refine the best R hypotheses (and their turns) on the dense cloud (0 = off, the paper)"),
    flips: Optional[bool] = typer.Option(None, "--flips/--no-flips", help="with --refine: also try each refined pose turned 180 deg"),
    solver: Optional[str] = typer.Option(None, "--solver", help="svd | svd+icp | ransac | ransac+icp | fpfh+icp | ..."),
    seed: Optional[int] = typer.Option(None, "--seed"),
    threads: Optional[int] = typer.Option(None, "--threads", help="torch CPU threads"),
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda | cuda:N (under torchrun cuda means cuda:LOCAL_RANK)"),
    precision: Optional[str] = typer.Option(None, "--precision", help="fp32 | bf16 (autocast around the networks)"),
    shard: Optional[str] = typer.Option(None, "--shard", help="I/N: only images whose index mod N is I; writes FILE.shard-I-of-N.csv "
                                        "(under torchrun: RANK/WORLD_SIZE); join them with `flose merge-results`"),
    masks: str = typer.Option("gt", "--masks", help="gt (mask_visib) | detections"),
    detections: Optional[Path] = typer.Option(None, "--detections", help="BOP detections JSON (COCO RLE masks)"),
    targets: str = typer.Option("test_targets_bop19.json", "--targets"),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="continue an interrupted run with the same settings"),
    max_images: Optional[int] = typer.Option(None, "--max-images"),
    overlays: Optional[Path] = typer.Option(None, "--overlays", help="folder for one labelled overlay PNG per image"),
    allow_unseen: bool = typer.Option(False, "--allow-unseen", help="run on meshes the checkpoint was not trained on"),
    strict: bool = typer.Option(False, "--strict", help="stop at the first bad image or instance instead of skipping it"),
):
    """Estimate poses: a BOP split -> results CSV (`flose evaluate` scores it), or one example folder -> pose.json."""
    if (dataset is None) == (input_dir is None):
        raise FloseInputError(None, "pass exactly one of --dataset and --input", "--dataset DIR --out FILE.csv, or --input DIR --out OUT_DIR")
    sh = parse_shard(shard) if shard is not None else (shard_from_env() if dataset is not None else None)
    if shard is not None and input_dir is not None:
        raise FloseInputError(None, "--shard splits a --dataset run", "drop --shard with --input")
    if device == "cuda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"  # torchrun: one GPU per process
    cfg = inference_config(preset, steps=steps, hypotheses=hypotheses, points=points, select=select, refine=refine,
                           flips=flips, solver=solver, seed=seed, threads=threads, device=device, precision=precision)
    c = _console()
    # the inputs, the outputs and the device are checked before the model loads
    _check_device(device)
    _check_checkpoint(checkpoint)
    req = None
    if input_dir is not None:
        req = load_example(input_dir)
        _check_out_folder(out, "output folder")
    if dataset is not None:
        _check_dataset_run(dataset, split, out, masks, detections, targets, max_images)
    est = PoseEstimator(checkpoint, cfg, allow_unseen=allow_unseen)
    name = cfg.matching_preset()
    c.print(f"checkpoint {est.run_dir}; inference {name + ' preset' if name else 'settings'}: {cfg.summary()}")
    if input_dir is not None:
        e = predict_example(est, input_dir, out, request=req)
        label = {"ok": "ok", "low_confidence": f"LOW CONFIDENCE: depth check {e.check:.2f} < {cfg.low_confidence}",
                 "failed": f"FAILED: {e.message}"}[e.status]
        c.print(f"pose ({label}): score {e.score:.3f}, t = {np.round(e.t, 1).tolist()} mm")
        c.print("seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in e.times.items()))
        c.print(f"wrote {out}/pose.json, overlay.png, scene.ply")
        return {"ok": 0, "low_confidence": EXIT_LOW_CONFIDENCE, "failed": EXIT_FAILED}[e.status]
    if sh is not None:
        out = shard_csv_path(out, sh)
        c.print(f"shard {sh[0]}/{sh[1]} -> {out}")
    summary = predict_dataset(est, dataset, split, out, masks=masks, detections=detections, targets_filename=targets,
                              resume=resume, max_images=max_images, overlays_dir=overlays, strict=strict,
                              progress=not _QUIET["on"], shard=sh)
    m = summary["mean_seconds_per_object"]
    c.print(f"{summary['estimates']} estimates on {summary['images']} images ({summary['resumed_images']} resumed; "
            f"{summary['low_confidence']} low-confidence, {summary['failed']} failed, {summary['skipped']} skipped) -> {out}")
    c.print("mean seconds per object: " + ", ".join(f"{k} {v:.3f}" for k, v in m.items()))
    if summary["skipped"]:
        c.print(f"[yellow]finished with {summary['skipped']} skipped or failed items[/] (first: "
                f"{'; '.join(summary['skip_reasons'][:3])}); all in {out}.skipped.jsonl")
        return EXIT_SKIPS
    return 0


@app.command("merge-results")
def merge_results_cmd(
    shards: list[Path] = typer.Argument(..., help="the FILE.shard-I-of-N.csv files of every shard"),
    out: Path = typer.Option(..., "--out", help="merged results CSV"),
):
    """Join the CSVs of a sharded `flose predict --shard I/N` run into one BOP CSV (settings checked)."""
    s = merge_results(out, shards)
    _console().print(f"{s['estimates']} estimates on {s['images']} images from {len(shards)} shards -> {out}")


def _check_dataset_run(dataset: Path, split: str, out: Path, masks: str, detections: Optional[Path], targets: str,
                       max_images: Optional[int]) -> None:
    """Every input of `flose predict --dataset` that can be checked without the model."""
    ds = BopDataset(dataset)
    ds.scene_ids(split)
    ds.models_info  # noqa: B018 (read and validated)
    check_writable(out, "results CSV")
    if masks not in ("gt", "detections"):
        raise FloseInputError(None, f"unknown --masks {masks!r}", "use gt (mask_visib) or detections (with --detections FILE)",
                              field="--masks")
    if max_images is not None and max_images < 1:
        raise FloseInputError(None, f"--max-images {max_images} is not positive", "pass a positive count, or leave it out for all",
                              field="--max-images")
    if detections is not None:
        if not detections.is_file():
            raise FloseInputError(detections, "detections file not found", "pass the BOP detections JSON", field="--detections")
        read_detections(detections)  # validated now, not after the model has loaded
    elif masks == "detections":
        raise FloseInputError(None, "--masks detections needs --detections FILE.json", "pass the BOP detections file",
                              field="--masks")
    ds.targets(split, targets, required=targets != "test_targets_bop19.json")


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
    seed: int = typer.Option(0, "--seed", help="seed of the synthetic test split"),
    scenes: int = typer.Option(3, "--scenes"),
    images_per_scene: int = typer.Option(5, "--images-per-scene"),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="default: the packaged model"),
    preset: str = typer.Option("accurate", "--preset", help=f"inference preset: {' | '.join(INFERENCE_PRESETS)}"),
    paper: bool = typer.Option(False, "--paper", help="the same as --preset paper"),
    steps: Optional[int] = typer.Option(None, "--steps"),
    hypotheses: Optional[int] = typer.Option(None, "--hypotheses"),
    points: Optional[int] = typer.Option(None, "--points"),
    select: Optional[str] = typer.Option(None, "--select"),
    refine: Optional[int] = typer.Option(None, "--refine"),
    flips: Optional[bool] = typer.Option(None, "--flips/--no-flips"),
    threads: Optional[int] = typer.Option(None, "--threads"),
    device: Optional[str] = typer.Option(None, "--device"),
    real: Optional[Path] = typer.Option(None, "--real", help="also run on the BOP-format sets under this folder (lmo/, tyol/)"),
):
    """The embedded default: poses on a synthetic test split and on a real LM-O image (bundled), AR and stage times."""
    cfg = inference_config("paper" if paper else preset, steps=steps, hypotheses=hypotheses, points=points,
                           select=select, refine=refine, flips=flips, threads=threads, device=device)
    for name, v in (("--scenes", scenes), ("--images-per-scene", images_per_scene)):
        if v < 1:
            raise FloseInputError(None, f"{name} {v} is not positive", f"pass {name} 1 or more")
    _check_device(device)
    _check_checkpoint(checkpoint)
    if real is not None and not real.is_dir():
        raise FloseInputError(real, "--real folder not found", "pass the folder that holds the BOP sets (lmo/, tyol/)",
                              field="--real")
    _check_out_folder(out, "demo folder")
    run_demo(out, cfg, seed=seed, scenes=scenes, images_per_scene=images_per_scene, console=_console(),
             checkpoint=checkpoint, real_root=real)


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
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:  # click usage errors, and user-input errors from libraries
        usage, abort = _click_exception_types()
        if isinstance(exc, usage):
            exc.show()
            return exc.exit_code
        if isinstance(exc, abort):
            print("interrupted: rerun the same command to resume", file=sys.stderr)
            return 130
        if isinstance(exc, OSError) and exc.filename:
            print(f"error: {exc.filename}: {exc.strerror or exc} (fix: check the path and its permissions)", file=sys.stderr)
            return 2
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
