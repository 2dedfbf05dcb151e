"""The training loop: one phase of one model, the same code on CPU, one GPU and torchrun DDP.

Two phases (paper): ``encoder`` (overlap BCE, phase 1), then ``flow`` (CFM, encoder frozen, phase 2).
:class:`Trainer` owns gradient accumulation, autocast, the EMA of the weights, the learning-rate schedule,
checkpoints (``RUN_DIR/train_state/<phase>.safetensors`` + ``.json``, written atomically), resume and the
metrics CSV. torch's RNG is reseeded per micro-step, so resume and DDP reproduce an uninterrupted single-process
run (the flow loss is partition-independent). ``workers`` > 0 builds the training batches in DataLoader worker
processes (:mod:`flose.training.loader`): the same batches as in-process (``workers=0``), so the same run.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
import zlib
from contextlib import nullcontext
from pathlib import Path

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP

from flose.checkpoint import load_safetensors, load_safetensors_metadata, load_weights, save_safetensors
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.features.overlap.losses import match_recall, overlap_f1
from flose.io.files import write_json
from flose.model import FloseModel
from flose.training.data import TrainData
from flose.training.loader import StepBatchSampler, make_loader


class _PhaseModule(nn.Module):
    """Wraps the model so DDP sees one forward(batch) -> loss per phase."""

    def __init__(self, model: FloseModel, phase: str):
        super().__init__()
        self.model, self.phase = model, phase

    def forward(self, batch: dict):
        if self.phase == "encoder":
            return self.model.overlap_loss(batch)
        return self.model.flow_loss(batch)


def lr_factor(step: int, total: int, warmup: int, schedule: str, progress: float | None = None) -> float:
    """Learning-rate multiplier at optimiser ``step`` of ``total``: linear warm-up, then the schedule.

    progress: the fraction of the phase done, in [0, 1], when a time budget fits the schedule to the minutes
    (``Trainer.done_fraction``); the schedule then runs on the virtual step ``progress * total`` (never behind
    ``step``), so a budget-stopped phase ends at the schedule's tail instead of in the middle of it."""
    if step < warmup:
        return (step + 1) / max(1, warmup)
    if schedule == "constant":
        return 1.0
    v = step if progress is None else max(float(step), progress * total)
    p = (v - warmup) / max(1, total - warmup)
    if schedule == "step":
        return 1.0 if p < 0.6 else (0.1 if p < 0.85 else 0.01)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, p))) * 0.99 + 0.01


def dist_env() -> tuple[int, int, int]:
    """(world size, rank, local rank) from torchrun's environment; (1, 0, 0) in a plain process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def agree_max(x: float, device: torch.device, world: int) -> float:
    """The largest ``x`` over all processes (one value for all of them under DDP; ``x`` itself alone)."""
    if world <= 1:
        return float(x)
    t = torch.tensor([x], dtype=torch.float64, device=device if device.type == "cuda" else "cpu")
    torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return float(t.item())


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"opt.{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return tensors, {"param_groups": sd["param_groups"]}


def _unflatten_optimizer(tensors: dict, meta: dict) -> dict:
    state: dict = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, pid, name = k.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    return {"state": state, "param_groups": meta["param_groups"]}


class Trainer:
    """Runs one phase: accumulation, autocast, EMA, schedule, checkpoints, resume, metrics CSV, DDP."""

    def __init__(self, cfg: FloseConfig, model: FloseModel, data: TrainData, run_dir: Path, phase: str,
                 device: torch.device, progress: bool = True, workers: int = 0, prefetch_factor: int = 2):
        self.cfg, self.model, self.data, self.run_dir, self.phase = cfg, model, data, Path(run_dir), phase
        self.device, self.progress = device, progress
        self.workers, self.prefetch_factor = int(workers), int(prefetch_factor)
        self._batches = None  # the DataLoader's iterator while ``run`` uses workers
        self.world, self.rank, self.local = dist_env()
        tc = cfg.train
        self.total = tc.steps_encoder if phase == "encoder" else tc.steps_flow
        per_pass = tc.micro_batch * self.world
        if tc.batch_size % per_pass:
            raise FloseInputError(None, f"batch_size {tc.batch_size} is not a multiple of micro_batch x processes = {per_pass}",
                                  "choose batch_size = micro_batch x world_size x accumulation")
        self.accum = tc.batch_size // per_pass
        trainable = model.encoder if phase == "encoder" else model.flow
        for p in model.parameters():
            p.requires_grad_(False)
        for p in trainable.parameters():
            p.requires_grad_(True)
        self.trainable = trainable
        if phase == "flow":
            model.encoder.eval()
        self.module = _PhaseModule(model, phase)
        if self.world > 1:
            if device.type == "cuda":
                # the encoder's BatchNorm layers see one rank's micro-batch; synchronised, their statistics are the
                # global batch's (torch's SyncBatchNorm is CUDA-only; CPU/gloo runs keep per-rank statistics)
                self.module = nn.SyncBatchNorm.convert_sync_batchnorm(self.module)
            self.module = DDP(self.module, device_ids=[device.index] if device.type == "cuda" else None)
        lr = tc.lr_encoder if phase == "encoder" else tc.lr_flow
        self.opt = torch.optim.AdamW([p for p in trainable.parameters()], lr=lr, weight_decay=tc.weight_decay)
        self.base_lr = lr
        self.ema = {k: v.detach().clone().float() for k, v in trainable.state_dict().items()}
        self.step = 0
        self.elapsed = 0.0
        # time-fitted schedule (``run(budget_s=...)``): the phase's progress is the larger of step / total and
        # the share of the budget spent, counted from the progress ``p0`` it had when this run started
        self.budget_s: float | None = None
        self.p0 = 0.0
        self._t_call = 0.0
        amp = tc.amp if tc.amp != "auto" else ("bf16" if device.type == "cuda" else "fp32")
        self.autocast = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if amp == "bf16" else None
        self.state_path = self.run_dir / "train_state" / f"{phase}.safetensors"
        self.metrics_path = self.run_dir / f"metrics_{phase}.csv"

    # ---- checkpoints
    def save_checkpoint(self) -> None:
        if self.rank != 0:
            return
        tensors = {f"model.{k}": v for k, v in self.trainable.state_dict().items()}
        tensors.update({f"ema.{k}": v for k, v in self.ema.items()})
        ot, om = _flatten_optimizer(self.opt)
        tensors.update(ot)
        meta = {"phase": self.phase, "step": self.step, "elapsed_s": self.elapsed, "total_steps": self.total,
                "progress": self.done_fraction(), "optimizer": om}
        # the state's own metadata carries its step: one atomic file, so a kill between this write and the .json
        # (kept for people and the "phase done" check) cannot pair weights of one step with the count of another
        save_safetensors(self.state_path, tensors, {"train_state": json.dumps(meta)})
        write_json(self.state_path.with_suffix(".json"), meta)

    def load_checkpoint(self) -> bool:
        js = self.state_path.with_suffix(".json")
        if not self.state_path.is_file():
            return False
        own = load_safetensors_metadata(self.state_path).get("train_state")
        if own is None and not js.is_file():
            return False
        meta = json.loads(own) if own is not None else json.loads(js.read_text())
        d = load_safetensors(self.state_path)
        load_weights(self.trainable, {k[6:]: v for k, v in d.items() if k.startswith("model.")}, where=str(self.state_path))
        self.ema = {k[4:]: v.float().clone() for k, v in d.items() if k.startswith("ema.")}
        self.opt.load_state_dict(_unflatten_optimizer(d, meta["optimizer"]))
        self.step, self.elapsed = int(meta["step"]), float(meta["elapsed_s"])
        # a budget-fitted run may be ahead of step / total; a longer schedule (--resume --steps-*) restarts
        # the count from the steps done
        saved_p = float(meta.get("progress", 0.0))
        self.p0 = saved_p if int(meta.get("total_steps", self.total)) == self.total else self.step / max(1, self.total)
        return True

    def done_fraction(self) -> float:
        """Fraction of the phase done, in [0, 1]: step / total, or with a time budget the larger of that and
        ``p0 + (1 - p0) * minutes spent / budget`` (the wall time is the slowest process's under DDP)."""
        p = self.step / max(1, self.total)
        if self.budget_s:
            p = max(p, self.p0 + (1.0 - self.p0) * self._t_call / self.budget_s)
        return min(1.0, p)

    def export(self) -> Path:
        """Final (EMA) weights of the phase -> RUN_DIR/<encoder|flow>.safetensors."""
        path = self.run_dir / f"{self.phase}.safetensors"
        if self.rank == 0:
            save_safetensors(path, {k: v for k, v in self.ema.items()}, {"phase": self.phase, "step": self.step})
        return path

    # ---- one optimiser step
    def train_step(self) -> dict:
        tc = self.cfg.train
        self.module.train()
        if self.phase == "flow":
            self.model.encoder.eval()
        for g in self.opt.param_groups:
            g["lr"] = self.base_lr * lr_factor(self.step, self.total, tc.warmup_steps, tc.schedule,
                                                self.done_fraction() if self.budget_s else None)
        self.opt.zero_grad(set_to_none=True)
        logs: dict = {}
        for a in range(self.accum):
            batch = self._next_batch(a)
            torch.manual_seed(zlib.crc32(f"{tc.seed}/{self.phase}/{self.step}/{a}/{self.rank}".encode()))
            sync = a == self.accum - 1 or self.world == 1
            ctx = self.module.no_sync() if (self.world > 1 and not sync) else nullcontext()
            with ctx:
                if self.autocast is not None:
                    with self.autocast():
                        loss, parts = self.module(batch)
                else:
                    loss, parts = self.module(batch)
                (loss / self.accum).backward()
            for k, v in parts.items():
                if isinstance(v, float):
                    logs[k] = logs.get(k, 0.0) + v / self.accum
        gn = torch.nn.utils.clip_grad_norm_(self.trainable.parameters(), tc.grad_clip)
        self.opt.step()
        self.step += 1
        with torch.no_grad():
            # warm-up of the average (as timm's ModelEmaV3): early steps do not dominate a short run
            d = min(tc.ema_decay, (1.0 + self.step) / (10.0 + self.step))
            for k, v in self.trainable.state_dict().items():
                if v.dtype.is_floating_point:
                    self.ema[k].mul_(d).add_(v.detach().float(), alpha=1 - d)
                else:
                    self.ema[k].copy_(v)
        logs["grad_norm"] = float(gn)
        logs["lr"] = self.opt.param_groups[0]["lr"]
        return logs

    def _next_batch(self, a: int) -> dict:
        """Micro-batch ``a`` of this rank at the current step: from the workers, or built here."""
        if self._batches is None:
            mb = self.cfg.train.micro_batch
            first = (a * self.world + self.rank) * mb
            return self.data.batch(self.phase, self.step, range(first, first + mb), self.device)
        b = next(self._batches)
        return {k: v.to(self.device, non_blocking=True) for k, v in b.items()}

    def _start_workers(self):
        """A DataLoader over this rank's micro-batches of steps ``self.step .. total - 1`` (None: workers = 0)."""
        if self.workers <= 0:
            return None
        sampler = StepBatchSampler(self.phase, self.step, self.total, self.accum, self.cfg.train.micro_batch,
                                   self.world, self.rank)
        loader = make_loader(self.data, sampler, self.workers, self.prefetch_factor,
                             pin_memory=self.device.type == "cuda")
        self._batches = iter(loader)
        return loader

    def val_keys(self) -> list[str]:
        """The keys :meth:`validate` returns for this phase (the metrics CSV's header: its first row has none)."""
        if self.phase == "flow":
            return ["val_loss"]
        keys = ["val_loss", "val_precision", "val_recall", "val_f1", "val_accuracy", "val_match10"]
        return keys + (["val_loss_match"] if self.cfg.encoder.match_weight > 0 else [])

    @torch.no_grad()
    def validate(self, n: int = 64) -> dict:
        """Encoder: overlap precision/recall/F1 on held-out images; flow: the CFM loss there (fixed draws)."""
        if not len(self.data.val_idx):
            return {}
        self.module.eval()
        batch = self.data.batch(self.phase, 0, range(n), self.device, val=True)
        if self.phase == "encoder":
            _, parts = self.model.overlap_loss(batch)
            m = overlap_f1(parts["logits"], parts["labels"])
            m["match10"] = match_recall(parts["o_q"], parts["o_t"], batch["q"], batch["t_r"], batch["y_t"], 0.1)
            extra = {"val_loss_match": parts["loss_match"]} if "loss_match" in parts else {}
            return {"val_" + k: float(v) for k, v in m.items()} | {"val_loss": parts["loss"]} | extra
        _, parts = self.model.flow_loss(batch)
        return {"val_loss": parts["loss"]}

    def run(self, budget_s: float | None = None, resume: bool = False, stop_at_step: int | None = None) -> dict:
        """Train until ``total`` steps, the time budget, or ``stop_at_step`` (a scripted interruption:
        the checkpoint is written as if the run had been stopped there).

        budget_s: wall seconds for this call. The learning-rate schedule is fitted to it (``done_fraction``): the
        cosine reaches its tail when the budget is spent, however many steps that took, so a budget-stopped
        phase is as annealed as a finished one. Without a budget the schedule is a function of the step alone
        (bit-reproducible, resumable to the same weights)."""
        tc = self.cfg.train
        if resume and self.load_checkpoint() and self.rank == 0:
            print(f"[{self.phase}] resumed at step {self.step}/{self.total}")
        self.budget_s = budget_s if budget_s and budget_s > 0 else None
        self._t_call = 0.0
        t_start = time.perf_counter()
        last_ckpt = time.perf_counter()
        bar = None
        if self.progress and self.rank == 0:
            from tqdm import tqdm  # only for the progress bar

            bar = tqdm(total=self.total, initial=self.step, desc=f"train {self.phase}", unit="step")
        new_file = not self.metrics_path.is_file() or self.step == 0
        fh = open(self.metrics_path, "w" if new_file else "a", newline="") if self.rank == 0 else None
        writer = None
        last: dict = {}
        stopped_by_budget = False
        loader = self._start_workers()
        try:
            while self.step < self.total and self.done_fraction() < 1.0:
                t0 = time.perf_counter()
                logs = self.train_step()
                self.elapsed += time.perf_counter() - t0
                if tc.val_every and self.step % tc.val_every == 0:
                    logs.update(self.validate())
                last = logs
                if fh is not None and (self.step % tc.log_every == 0 or self.step == self.total or "val_loss" in logs):
                    row = {"step": self.step, "elapsed_s": round(self.elapsed, 3), **logs}
                    if writer is None:
                        if new_file:
                            keys = ["step", "elapsed_s", "loss", "grad_norm", "lr", *self.val_keys()]
                            keys += [k for k in row if k not in keys]
                        else:  # appending (resume): the file's own header, whatever version wrote it
                            with open(self.metrics_path, newline="") as f:
                                keys = next(csv.reader(f), None) or list(row)
                        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
                        if new_file:
                            writer.writeheader()
                    writer.writerow(row)
                    fh.flush()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{logs.get('loss', float('nan')):.4f}")
                if tc.checkpoint_minutes > 0 and time.perf_counter() - last_ckpt > 60 * tc.checkpoint_minutes:
                    self.save_checkpoint()
                    last_ckpt = time.perf_counter()
                if self.budget_s is not None:
                    # every process takes the slowest one's clock: one learning rate, one stopping step
                    self._t_call = agree_max(time.perf_counter() - t_start, self.device, self.world)
                    if self.step < self.total and self.done_fraction() >= 1.0:
                        stopped_by_budget = True
                        break
                if stop_at_step is not None and self.step >= stop_at_step:
                    break
        finally:
            self._batches = None
            del loader  # the workers stop (a budget or --stop-at-step stop leaves prefetched batches unused)
            if bar is not None:
                bar.close()
            if fh is not None:
                fh.close()
        self.save_checkpoint()
        self.export()
        final = self.validate() if self.rank == 0 else {}
        return {"phase": self.phase, "steps": self.step, "total_steps": self.total, "elapsed_s": self.elapsed,
                "wall_s": time.perf_counter() - t_start, "stopped_by_budget": stopped_by_budget,
                "progress": self.done_fraction(), "last": last, "final_val": final}
