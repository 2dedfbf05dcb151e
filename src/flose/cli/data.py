"""`flose synth`, `flose evaluate`, `flose check`, `flose show`: dataset commands."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from flose.cli.app import QUIET, app, at_least, check_out_folder, console
from flose.errors import FloseInputError
from flose.eval.evaluate import evaluate_results, print_scores
from flose.geometry.render import Renderer
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv
from flose.io.check import check_dataset
from flose.io.files import check_writable, write_json, write_png
from flose.synth import SynthConfig, generate_dataset
from flose.viz import caption, overlay_poses, side_by_side


@app.command()
def synth(
    out: Path = typer.Option(..., "--out", help="output dataset folder"),
    models: Optional[Path] = typer.Option(None, "--models", help="BOP models folder (obj_*.ply in mm); default: built-in objects"),
    builtin: Optional[str] = typer.Option(None, "--builtin", help="built-in objects without --models: default (ids "
                                          "1-7), all (adds the hard label_can, id 8) or ids like 1,5,8"),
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
    at_least("--scenes", scenes, 1)
    at_least("--images-per-scene", images_per_scene, 1)
    if not [x for x in splits.split(",") if x.strip()]:
        raise FloseInputError(None, f"--splits {splits!r} names no split", "e.g. --splits train_pbr,test", field="--splits")
    if models is not None and not models.is_dir():
        raise FloseInputError(models, "models folder not found", "pass a BOP models folder (obj_XXXXXX.ply in mm)",
                              field="--models")
    check_out_folder(out, "dataset folder")
    cfg = SynthConfig(width=width, height=height)
    stats = generate_dataset(out, models_dir=models, scenes=scenes, images_per_scene=images_per_scene, seed=seed,
                             splits=tuple(s for s in splits.split(",") if s), config=cfg, overwrite=overwrite,
                             resume=resume, progress=not QUIET["on"], builtin=builtin)
    c = console()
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
    workers: int = typer.Option(1, "--workers", help="processes computing the errors of different images (scores "
                                "identical for any count)"),
):
    """Score a results CSV with the BOP 2019 protocol (VSD, MSSD, MSPD, AR)."""
    at_least("--workers", workers, 1)
    if out is not None:
        check_writable(out, "scores JSON")
    BopDataset(dataset).scene_ids(split)  # the dataset and split exist (before the progress bar)
    t0 = time.perf_counter()
    scores = evaluate_results(dataset, split, results, targets_filename=targets, progress=True, workers=workers)
    scores["eval_seconds"] = time.perf_counter() - t0
    print_scores(scores, console())
    if out is not None:
        write_json(out, scores)
        console().print(f"scores written to {out}")


@app.command()
def check(
    dataset: Path = typer.Argument(..., help="BOP dataset folder"),
    results: Optional[Path] = typer.Option(None, "--results", help="also validate this results CSV"),
    split: Optional[str] = typer.Option(None, "--split", help="split(s) to check, comma-separated (default: all)"),
    max_images: int = typer.Option(20, "--max-images", help="images per split whose pixels are checked (0 = all)"),
):
    """Validate a BOP dataset (files, keys, units, K) and optionally a results CSV."""
    at_least("--max-images", max_images, 0)
    rep = check_dataset(dataset, splits=split.split(",") if split else None, results=results,
                        max_images=max_images or None)
    c = console()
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
    console().print(f"overlay written to {out} ({len(gt_poses)} GT, {len(est_poses)} estimates)")


