"""`flose train` (with its flag and file checks) and `flose export`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flose.cli.app import APPEARANCE_HELP, QUIET, app, check_device, check_out_folder, console
from flose.checkpoint import export_checkpoint
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.flow.cfm import TIME_DISTS
from flose.io.bop import BopDataset
from flose.training import train as run_train


def _check_train_args(dataset, out, split, preset, phase, max_minutes, resume, init, steps_encoder, steps_flow,
                      batch_size, micro_batch, threads, stop_at_step, overwrite, amp, device=None, workers=0) -> None:
    """Every flag and file of `flose train`, before any data preparation."""
    presets = FloseConfig.preset_names()
    if preset not in presets:
        raise FloseInputError(None, f"unknown preset {preset!r}", f"use one of {', '.join(presets)}", field="--preset")
    if phase not in (None, "encoder", "flow"):
        raise FloseInputError(None, f"unknown phase {phase!r}", "use --phase encoder or --phase flow", field="--phase")
    for name, v, lo in (("--steps-encoder", steps_encoder, 0), ("--steps-flow", steps_flow, 0), ("--batch-size", batch_size, 1),
                        ("--micro-batch", micro_batch, 1), ("--threads", threads, 1), ("--stop-at-step", stop_at_step, 1),
                        ("--workers", workers, 0)):
        if v is not None and v < lo:
            raise FloseInputError(None, f"{name} {v} is below {lo}", f"pass {name} {lo} or more", field=name)
    if max_minutes is not None and not max_minutes > 0:
        raise FloseInputError(None, f"--max-minutes {max_minutes} is not positive", "pass a positive budget in minutes")
    if amp not in (None, "bf16", "fp32", "auto"):
        raise FloseInputError(None, f"unknown --amp {amp!r}", "use bf16, fp32 or auto")
    check_device(device)
    check_out_folder(out, "run directory")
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
    device: Optional[str] = typer.Option(None, "--device", help="cpu | cuda | cuda:N (default: cuda when available, else cpu; under torchrun cuda means cuda:LOCAL_RANK)"),
    amp: Optional[str] = typer.Option(None, "--amp", help="bf16 | fp32 | auto (bf16 on CUDA)"),
    workers: int = typer.Option(0, "--workers", help="DataLoader worker processes (per rank) that build the training "
                                "samples; 0 = in the training process (the same results with any number)"),
    grad_checkpoint: Optional[bool] = typer.Option(None, "--grad-checkpoint/--no-grad-checkpoint", help="recompute the flow model's activations in the backward pass (less memory)"),
    time_dist: Optional[str] = typer.Option(None, "--time-dist", help="flow phase: law of the training times t, "
                                            f"{' | '.join(TIME_DISTS)} (default: the preset's, u_shaped)"),
    rot_curriculum: Optional[float] = typer.Option(None, "--rot-curriculum", help="flow phase: share of the flow steps "
                                                   "over which the target cloud is turned from the model's orientation "
                                                   "back to the observed one (0 = off, the default)"),
):
    """Train the overlap encoder (phase 1) and the flow model (phase 2); one loop for CPU, GPU and torchrun DDP."""
    from dataclasses import replace

    _check_train_args(dataset, out, split, preset, phase, max_minutes, resume, init, steps_encoder, steps_flow,
                      batch_size, micro_batch, threads, stop_at_step, overwrite, amp, device, workers)
    if threads:
        import torch  # only to set the thread count

        torch.set_num_threads(threads)
    cfg = FloseConfig.preset_config(preset)
    tr = cfg.train
    for name, val in (("steps_encoder", steps_encoder), ("steps_flow", steps_flow), ("batch_size", batch_size),
                      ("micro_batch", micro_batch), ("seed", seed), ("amp", amp)):
        if val is not None:
            tr = replace(tr, **{name: val})
    if time_dist is not None:
        if time_dist not in TIME_DISTS:
            raise FloseInputError(None, f"unknown --time-dist {time_dist!r}", f"use one of {', '.join(TIME_DISTS)}",
                                  field="--time-dist")
        tr = replace(tr, time_dist=time_dist)
    if rot_curriculum is not None:
        if not 0.0 <= rot_curriculum <= 1.0:
            raise FloseInputError(None, f"--rot-curriculum {rot_curriculum} is outside [0, 1]",
                                  "pass the share of the flow steps, e.g. 0.5, or 0 for off", field="--rot-curriculum")
        tr = replace(tr, rot_curriculum=rot_curriculum)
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
                    progress=not QUIET["on"], workers=workers)
    c = console()
    for ph in ("encoder", "flow"):
        r = rep.get(ph)
        if r and "steps" in r:
            v = r.get("final_val", {})
            extra = f", held-out F1 {v['val_f1']:.3f}" if "val_f1" in v else (f", held-out loss {v['val_loss']:.4f}" if "val_loss" in v else "")
            c.print(f"{ph}: {r['steps']}/{r['total_steps']} steps in {r['elapsed_s'] / 60:.1f} min{extra}"
                    + (" (stopped by the time budget)" if r["stopped_by_budget"] else ""))
    c.print(f"run directory: {out}")


@app.command()
def export(
    run: Path = typer.Option(..., "--run", help="run directory of `flose train`"),
    out: Path = typer.Option(..., "--out", help="folder for the inference-only checkpoint"),
    fp32: bool = typer.Option(False, "--fp32", help="keep float32 weights (default: float16, half the size)"),
    appearance: Optional[str] = typer.Option(None, "--appearance", help=APPEARANCE_HELP),
):
    """Write an inference-only checkpoint (weights, config, PCA basis, object fingerprints) from a run."""
    sizes = export_checkpoint(run, out, half=not fp32, appearance=appearance)
    console().print(f"exported to {out}: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sizes.items()))


