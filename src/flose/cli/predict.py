"""`flose predict`, `flose merge-results` and `flose demo`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from flose.cli.app import (APPEARANCE_HELP, EXIT_FAILED, EXIT_LOW_CONFIDENCE, EXIT_SKIPS, QUIET, app, check_checkpoint, check_device,
                           check_out_folder, console, inference_config)
from flose.demo import run_demo
from flose.errors import FloseInputError
from flose.inference.config import PRESETS as INFERENCE_PRESETS
from flose.inference.estimator import PoseEstimator
from flose.inference.dataset import merge_results, parse_shard, predict_dataset, shard_csv_path, shard_from_env
from flose.inference.example import load_example, predict_example
from flose.io.bop import BopDataset
from flose.io.results import read_detections
from flose.io.files import check_writable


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
    refine_points: Optional[int] = typer.Option(None, "--refine-points", help="target points of that refinement"),
    refine_exit: Optional[float] = typer.Option(None, "--refine-exit", help="with --refine: keep an object's best refined "
                                                "hypothesis without refining the others when it scores at least this "
                                                "(faster, can lose accuracy: docs/speed.md#early-exit-of-the-refinement)"),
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
    appearance: Optional[str] = typer.Option(None, "--appearance", help=APPEARANCE_HELP),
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
                           refine_points=refine_points, refine_exit=refine_exit, flips=flips, solver=solver, seed=seed, threads=threads, device=device, precision=precision)
    c = console()
    # the inputs, the outputs and the device are checked before the model loads
    check_device(device)
    check_checkpoint(checkpoint)
    req = None
    if input_dir is not None:
        req = load_example(input_dir)
        check_out_folder(out, "output folder")
    if dataset is not None:
        _check_dataset_run(dataset, split, out, masks, detections, targets, max_images)
    est = PoseEstimator(checkpoint, cfg, allow_unseen=allow_unseen, appearance=appearance)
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
                              progress=not QUIET["on"], shard=sh)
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
    console().print(f"{s['estimates']} estimates on {s['images']} images from {len(shards)} shards -> {out}")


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
    check_device(device)
    check_checkpoint(checkpoint)
    if real is not None and not real.is_dir():
        raise FloseInputError(real, "--real folder not found", "pass the folder that holds the BOP sets (lmo/, tyol/)",
                              field="--real")
    check_out_folder(out, "demo folder")
    run_demo(out, cfg, seed=seed, scenes=scenes, images_per_scene=images_per_scene, console=console(),
             checkpoint=checkpoint, real_root=real)


