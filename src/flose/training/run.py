"""``flose train``: both phases (or one) into a run directory, with time budgets, resume and initialisation."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from flose.checkpoint import MANIFEST, PHASES, load_safetensors, load_weights, write_manifest
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.geometry.mesh import mesh_fingerprint
from flose.io.files import write_json
from flose.model import FloseModel
from flose.training.data import TrainData
from flose.training.trainer import Trainer, agree_max, dist_env


def train(cfg: FloseConfig, dataset: str | Path, split: str, run_dir: str | Path, phase: str | None = None,
          max_minutes: float | None = None, resume: bool = False, init: str | Path | None = None,
          progress: bool = True, device: str | None = None, max_images: int | None = None,
          stop_at_step: int | None = None, resume_steps: dict | None = None, workers: int = 0) -> dict:
    """Train both phases (or one) into ``run_dir``. ``max_minutes`` bounds the whole call: the encoder gets
    ``cfg.train.encoder_budget_share`` of it (after data preparation; cpu 45 %, paper 30 %), the flow the rest;
    each phase's learning-rate schedule is fitted to its minutes (``Trainer.run``), so a budget-stopped run ends
    annealed.

    resume_steps: with ``resume``, new schedule lengths for the saved run, e.g. ``{"steps_flow": 3100}``
    (``flose train --resume --steps-flow N``): the run continues from its checkpoint on a cosine schedule that
    now spans N steps (longer: training goes on; shorter than done: the phase is complete). Everything else
    comes from the run's ``config.json``.

    workers: DataLoader worker processes per rank that build the training batches (0: in this process; the
    results are the same with any number)."""
    t_call = time.perf_counter()
    run_dir = Path(run_dir)
    world, rank, local = dist_env()
    if device is None:
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    elif device == "cuda":  # under torchrun each process takes its own GPU (cuda means cuda:LOCAL_RANK)
        device = f"cuda:{local}"
    dev = torch.device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    cfg_path = run_dir / "config.json"
    if rank == 0:  # the model files change below: the old manifest no longer holds (a new one is written at the end)
        (run_dir / MANIFEST).unlink(missing_ok=True)
    if cfg_path.is_file() and resume:
        saved = FloseConfig.from_dict(json.loads(cfg_path.read_text()))
        if resume_steps:
            bad = set(resume_steps) - {"steps_encoder", "steps_flow"}
            if bad:
                raise ValueError(f"resume_steps takes steps_encoder / steps_flow, got {sorted(bad)}")
            new = replace(saved, train=replace(saved.train, **resume_steps))
            if new.train != saved.train and rank == 0:
                print(f"note: resuming with new schedule lengths {resume_steps} (were "
                      f"{ {k: getattr(saved.train, k) for k in resume_steps} })")
                write_json(cfg_path, new.to_dict())
            saved = new
        if saved.to_dict() != cfg.to_dict() and rank == 0:
            print("note: resuming with the run directory's config.json (it differs from the command line)")
        cfg = saved
    elif cfg_path.is_file() and phase == "flow":
        # phase 2 on a trained encoder: the encoder and data settings are the run's; the flow model, the
        # feature switches (ablations) and the optimisation settings are the command line's
        saved = FloseConfig.from_dict(json.loads(cfg_path.read_text()))
        merged = replace(saved, flow=cfg.flow, train=cfg.train, use_overlap=cfg.use_overlap,
                         use_appearance=cfg.use_appearance)
        if merged.to_dict() != saved.to_dict() and rank == 0:
            print("note: flow phase with the run's encoder/data settings and the command line's flow/train settings")
        cfg = merged
        if rank == 0:
            write_json(cfg_path, cfg.to_dict())
    elif rank == 0:
        write_json(cfg_path, cfg.to_dict())
    torch.manual_seed(cfg.train.seed)
    model = FloseModel(cfg).to(dev)
    report = {"init": None}
    if init is not None:
        ip = Path(init)
        rep = {}
        for name in PHASES:
            w = (ip / f"{name}.safetensors") if ip.is_dir() else ip
            if w.is_file():
                rep[name] = load_weights(model.encoder if name == "encoder" else model.flow, load_safetensors(w), strict=False)
        report["init"] = {k: {kk: len(vv) for kk, vv in v.items()} for k, v in rep.items()}
        if rank == 0:
            print(f"initialised from {init}: {report['init']}")
    if phase == "flow" or (phase is None and resume):
        w = run_dir / "encoder.safetensors"
        if w.is_file():
            load_weights(model.encoder, load_safetensors(w), where=str(w))
    # a fresh training fits its own appearance PCA; a resumed one or a flow phase keeps the run's
    data = TrainData(cfg, dataset, split, run_dir, progress=progress and rank == 0, max_images=max_images,
                     fit_pca=not resume and phase in (None, "encoder"))
    if rank == 0:
        write_json(run_dir / "objects.json", {"obj_ids": data.obj_ids, "diameters": {str(k): v for k, v in data.diameters.items()},
                                              "fingerprints": {str(k): mesh_fingerprint(q.model) for k, q in data.query.items()},
                                              "dataset": str(Path(dataset).resolve()), "split": split,
                                              "train_instances": len(data.train_idx), "val_instances": len(data.val_idx)})
    phases = [phase] if phase else list(PHASES)
    # --max-minutes counts from the start of this call (data preparation included); the encoder gets
    # ``encoder_budget_share`` of what is left after the preparation, the flow everything that is left when the
    # encoder is done (an encoder that finishes early hands its minutes on)
    if not 0.0 < cfg.train.encoder_budget_share < 1.0:
        raise ValueError(f"encoder_budget_share must be in (0, 1), got {cfg.train.encoder_budget_share}")
    share = {"encoder": cfg.train.encoder_budget_share, "flow": 1.0} if len(phases) == 2 else {phases[0]: 1.0}
    for ph in phases:
        if ph not in PHASES:
            raise FloseInputError(None, f"unknown phase {ph!r}", "use --phase encoder or --phase flow")
        budget = None
        if max_minutes is not None:
            left = 60.0 * max_minutes - (time.perf_counter() - t_call)
            budget = max(1.0, share[ph] * agree_max(left, dev, world))
        tr = Trainer(cfg, model, data, run_dir, ph, dev, progress=progress, workers=workers)
        done_json = tr.state_path.with_suffix(".json")
        done = json.loads(done_json.read_text()) if done_json.is_file() else {}
        if resume and done and (done["step"] >= tr.total or (done.get("progress", 0.0) >= 1.0
                                                             and done.get("total_steps") == tr.total)) \
                and (run_dir / f"{ph}.safetensors").is_file():
            load_weights(model.encoder if ph == "encoder" else model.flow, load_safetensors(run_dir / f"{ph}.safetensors"))
            report[ph] = {"phase": ph, "skipped": "already complete"}
            continue
        report[ph] = tr.run(budget, resume=resume, stop_at_step=stop_at_step)
        if stop_at_step is not None and tr.step < tr.total:
            break
        # later phases use the EMA weights of this one (in memory: every rank has them)
        tr.trainable.load_state_dict({k: v.to(dtype=tr.trainable.state_dict()[k].dtype) for k, v in tr.ema.items()})
    if world > 1:
        torch.distributed.barrier()
    if rank == 0:
        write_json(run_dir / "train_report.json", report)
        write_manifest(run_dir)
    return report
