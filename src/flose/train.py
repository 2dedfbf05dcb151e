"""Training: one loop for CPU, one GPU and DDP (``torchrun --nproc_per_node=K flose train ...``).

Two phases (paper): ``encoder`` (overlap BCE, phase 1), then ``flow`` (CFM, encoder frozen, phase 2).

Determinism and resume
    Every sample of every optimiser step is drawn from ``numpy.random.default_rng([seed, phase, step,
    global_index])`` (which instance, subsampling, augmentation, the flow's t and noise), and torch's
    RNG is reseeded per micro-step, so a run stopped after k steps and resumed from its checkpoint
    gives the same weights as an uninterrupted run, and 2 DDP processes see exactly the samples that
    1 process sees with the same global batch (the flow loss is partition-independent).
Checkpoints
    ``RUN_DIR/train_state/<phase>.safetensors`` (weights, EMA, optimiser state; no pickle) + ``.json``
    (step, elapsed time), written atomically every ``checkpoint_minutes`` and at the end. Final
    weights (EMA) go to ``RUN_DIR/encoder.safetensors`` / ``flow.safetensors``; with ``config.json``,
    ``pca.safetensors`` and ``features/`` that is everything ``flose predict`` needs.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from flose.config import FloseConfig
from flose.data.bop import BopDataset
from flose.data.io import atomic_write_bytes, write_json
from flose.data.samples import Augment, QuerySet, TargetCloud, lift_target, make_sample
from flose.errors import FloseInputError
from flose.model import FloseModel, collate

PHASES = ("encoder", "flow")


# =============================================================================================== I/O
def save_safetensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> None:
    """Atomic safetensors write (contiguous CPU copies)."""
    from safetensors.torch import save

    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()},
                metadata={k: str(v) for k, v in (metadata or {}).items()})
    atomic_write_bytes(path, data)


def load_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if not Path(path).is_file():
        raise FloseInputError(path, "weights file not found", "train first, or pass the run directory of a finished training")
    return load_file(str(path))


def load_weights(module: nn.Module, tensors: dict[str, torch.Tensor], strict: bool = True, where: str = "") -> dict:
    """Load by name; shapes must match. Returns {"missing": [...], "unexpected": [...], "mismatched": [...]}."""
    own = module.state_dict()
    ok, mismatched = {}, []
    for k, v in tensors.items():
        if k in own:
            if own[k].shape == v.shape:
                ok[k] = v
            else:
                mismatched.append(f"{k}: {tuple(v.shape)} vs {tuple(own[k].shape)}")
    missing = [k for k in own if k not in ok]
    unexpected = [k for k in tensors if k not in own]
    if strict and (missing or unexpected or mismatched):
        raise FloseInputError(where or None, f"weights do not match the model ({len(missing)} missing, "
                              f"{len(unexpected)} unexpected, {len(mismatched)} with other shapes)",
                              "use the checkpoint's own config.json / the same preset")
    module.load_state_dict(ok, strict=False)
    return {"missing": missing, "unexpected": unexpected, "mismatched": mismatched}


# =============================================================================================== data
def _is_val(scene_id: int, im_id: int, frac: float) -> bool:
    return (zlib.crc32(f"{scene_id}/{im_id}".encode()) % 10000) < frac * 10000


class TrainData:
    """Every instance of a BOP split lifted once (and its appearance features computed once), in RAM.

    The preparation is cached in ``RUN_DIR/cache/`` (safetensors), so a restarted run does not redo it.
    """

    def __init__(self, cfg: FloseConfig, dataset: str | Path, split: str, run_dir: str | Path, progress: bool = True,
                 obj_ids: list[int] | None = None, max_images: int | None = None):
        self.cfg, self.split = cfg, split
        self.ds = BopDataset(dataset)
        self.run_dir = Path(run_dir)
        info = self.ds.models_info
        self.obj_ids = sorted(obj_ids or info)
        self.diameters = {o: info[o].diameter for o in self.obj_ids}
        self.query = {o: QuerySet.build(self.ds.model(o), info[o].diameter, cfg.query_points, seed=cfg.train.seed)
                      for o in self.obj_ids}
        self.instances: list[dict] = []
        self.clouds: list[TargetCloud] = []
        self._prepare(progress, max_images)
        self.train_idx = [i for i, x in enumerate(self.instances) if not x["val"]]
        self.val_idx = [i for i, x in enumerate(self.instances) if x["val"]]
        if not self.train_idx:
            raise FloseInputError(self.ds.root / split, "no training instances",
                                  f"need GT instances with visib_fract >= {cfg.min_visib_fract} and >= {cfg.min_px} px")
        self.augment = Augment()

    # ---- preparation
    def _cache_key(self, max_images) -> str:
        c = self.cfg
        key = json.dumps({"v": 1, "root": str(self.ds.root.resolve()), "split": self.split, "objs": self.obj_ids,
                          "min_visib": c.min_visib_fract, "min_px": c.min_px, "app": c.appearance if c.use_appearance else None,
                          "views": c.appearance_views, "qp": c.query_points, "seed": c.train.seed, "max_images": max_images,
                          "val": c.train.val_fraction})
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def _prepare(self, progress: bool, max_images: int | None) -> None:
        cache = self.run_dir / "cache" / f"targets_{self.split}_{self._cache_key(max_images)}.safetensors"
        if cache.is_file():
            self._load_cache(cache)
            return
        cfg = self.cfg
        backend = None
        if cfg.use_appearance:
            from flose.features.appearance import make_backend, target_features

            backend = make_backend(cfg.appearance)
            # S^Q and the PCA first (it is fitted on S^Q only): each target's features are then projected to
            # F as soon as they are computed, so the raw G-wide features of the whole split never sit in RAM
            self._appearance(backend)
        images = []
        for sc in self.ds.scene_ids(self.split):
            for im in self.ds.image_ids(self.split, sc):
                images.append((sc, im))
        if max_images:
            images = images[:max_images]
        it = images
        if progress:
            from tqdm import tqdm

            it = tqdm(images, desc=f"lifting {self.split}", unit="img")
        for sc, im in it:
            gts = [g for g in self.ds.scene_gt(self.split, sc).get(im, []) if g.obj_id in self.query
                   and (g.visib_fract is None or g.visib_fract >= cfg.min_visib_fract)
                   and (g.px_count_visib is None or g.px_count_visib >= cfg.min_px)]
            if not gts:
                continue
            fr = self.ds.frame(self.split, sc, im, rgb=backend is not None, depth=True, masks="mask_visib")
            for g in gts:
                try:
                    tc = lift_target(fr.depth, fr.camera.K, fr.masks_visib[g.gt_id], min_points=cfg.min_px // 2)
                except FloseInputError:
                    continue  # too few valid depth pixels: not a useful training sample
                if backend is not None:
                    raw = target_features(backend, fr.rgb, fr.masks_visib[g.gt_id], tc.pixels)
                    tc.features = self.pca.transform(raw).astype(np.float16)
                self.instances.append(dict(scene_id=sc, im_id=im, gt_id=g.gt_id, obj_id=g.obj_id, R=g.R, t=g.t,
                                           val=_is_val(sc, im, cfg.train.val_fraction)))
                self.clouds.append(tc)
        if self.clouds:
            self._save_cache(cache)
            # train on exactly what a restarted run will read back (float32 points, float16 features)
            self.instances, self.clouds = [], []
            self._load_cache(cache)

    def _appearance(self, backend) -> None:
        """Query features per object (multi-view, cached), the PCA fitted on S^Q only and applied to S^Q
        (``self.pca`` then projects every S^T, in ``_prepare``)."""
        from flose.features.appearance import PCAProjector, query_features

        feat_dir = self.run_dir / "features"
        sq = {}
        for o, qs in self.query.items():
            sq[o] = query_features(backend, qs.model, qs.points, n_views=self.cfg.appearance_views, cache_dir=feat_dir).features
        pca = PCAProjector(self.cfg.feat_dim).fit([sq[o] for o in self.obj_ids])
        pca.save(self.run_dir / "pca.safetensors")
        self.pca = pca
        for o, qs in self.query.items():
            qs.features = pca.transform(sq[o]).astype(np.float16)

    def _save_cache(self, path: Path) -> None:
        if not self.clouds:
            return
        cat = lambda name: torch.from_numpy(np.concatenate([getattr(c, name) for c in self.clouds]))  # noqa: E731
        tensors = {"points": cat("points").float(), "normals": cat("normals").float(), "pixels": cat("pixels").int(),
                   "edge_dist": cat("edge_dist").float(),
                   "offsets": torch.tensor(np.cumsum([0] + [len(c.points) for c in self.clouds]), dtype=torch.int64),
                   "R": torch.tensor(np.stack([x["R"] for x in self.instances])),
                   "t": torch.tensor(np.stack([x["t"] for x in self.instances])),
                   "ids": torch.tensor([[x["scene_id"], x["im_id"], x["gt_id"], x["obj_id"], int(x["val"])] for x in self.instances])}
        if self.clouds[0].features is not None:
            tensors["features"] = cat("features").half()
            tensors["pca_mean"] = torch.from_numpy(self.pca.mean_)
            tensors["pca_components"] = torch.from_numpy(self.pca.components_)
            tensors["pca_explained_variance"] = torch.from_numpy(self.pca.explained_variance_)
            for o, qs in self.query.items():
                tensors[f"query_features_{o}"] = torch.from_numpy(qs.features).half()
        save_safetensors(path, tensors)

    def _load_cache(self, path: Path) -> None:
        d = load_safetensors(path)
        off = d["offsets"].numpy()
        for i in range(len(off) - 1):
            a, b = off[i], off[i + 1]
            sc, im, gid, oid, val = d["ids"][i].tolist()
            self.instances.append(dict(scene_id=sc, im_id=im, gt_id=gid, obj_id=oid, R=d["R"][i].numpy(), t=d["t"][i].numpy(), val=bool(val)))
            self.clouds.append(TargetCloud(d["points"][a:b].double().numpy(), d["normals"][a:b].double().numpy(),
                                           d["pixels"][a:b].numpy(), d["edge_dist"][a:b].numpy(),
                                           d["features"][a:b].numpy() if "features" in d else None))
        for o, qs in self.query.items():
            if f"query_features_{o}" in d:
                qs.features = d[f"query_features_{o}"].numpy()
        if "pca_mean" in d and not (self.run_dir / "pca.safetensors").is_file():
            from flose.features.appearance import PCAProjector

            pca = PCAProjector(self.cfg.feat_dim)
            pca.mean_, pca.components_ = d["pca_mean"].numpy(), d["pca_components"].numpy()
            pca.explained_variance_ = d["pca_explained_variance"].numpy()
            pca.save(self.run_dir / "pca.safetensors")

    # ---- sampling
    def sample(self, phase: str, step: int, index: int, val: bool = False):
        pool = self.val_idx if val else self.train_idx
        rng = np.random.default_rng([self.cfg.train.seed, PHASES.index(phase) + (10 if val else 0), step, index])
        k = pool[int(rng.integers(len(pool)))]
        x = self.instances[k]
        s = make_sample(self.query[x["obj_id"]], self.clouds[k], self.cfg.n_points, rng, x["R"], x["t"],
                        None if val else self.augment, self.cfg.eps_frac)
        s.meta["flow_t"] = float(_u_shaped(rng))
        s.meta["noise"] = rng.standard_normal((2 * self.cfg.n_points, 3)).astype(np.float32)
        return s

    def batch(self, phase: str, step: int, indices: range, device, val: bool = False) -> dict:
        samples = [self.sample(phase, step, i, val) for i in indices]
        b = collate(samples, self.cfg.feat_dim, device)
        b["flow_t"] = torch.tensor([s.meta["flow_t"] for s in samples], dtype=torch.float32, device=device)
        b["noise"] = torch.as_tensor(np.stack([s.meta["noise"] for s in samples]), device=device)
        return b


def _u_shaped(rng: np.random.Generator, a: float = 4.0, lo: float = 0.01) -> float:
    """One draw of the u-shaped time density (the same law as ``flose.flow.cfm.sample_time``), clamped to [lo, 1]."""
    from flose.flow.cfm import sample_time

    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    return float(sample_time(1, g, kind="u_shaped", clamp=(lo, 1.0), a=a)[0])


# =============================================================================================== loop
class _PhaseModule(nn.Module):
    """Wraps the model so DDP sees one forward(batch) -> loss per phase."""

    def __init__(self, model: FloseModel, phase: str):
        super().__init__()
        self.model, self.phase = model, phase

    def forward(self, batch: dict):
        if self.phase == "encoder":
            return self.model.overlap_loss(batch)
        return self.model.flow_loss(batch)


def _lr_factor(step: int, total: int, warmup: int, schedule: str, progress: float | None = None) -> float:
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


def _dist_env():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def _agree_max(x: float, device: torch.device, world: int) -> float:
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
                 device: torch.device, progress: bool = True):
        self.cfg, self.model, self.data, self.run_dir, self.phase = cfg, model, data, Path(run_dir), phase
        self.device, self.progress = device, progress
        self.world, self.rank, self.local = _dist_env()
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
            from torch.nn.parallel import DistributedDataParallel as DDP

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
        save_safetensors(self.state_path, tensors)
        write_json(self.state_path.with_suffix(".json"), {"phase": self.phase, "step": self.step, "elapsed_s": self.elapsed,
                                                          "total_steps": self.total, "progress": self.done_fraction(),
                                                          "optimizer": om})

    def load_checkpoint(self) -> bool:
        js = self.state_path.with_suffix(".json")
        if not (js.is_file() and self.state_path.is_file()):
            return False
        meta = json.loads(js.read_text())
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
            g["lr"] = self.base_lr * _lr_factor(self.step, self.total, tc.warmup_steps, tc.schedule,
                                                self.done_fraction() if self.budget_s else None)
        self.opt.zero_grad(set_to_none=True)
        logs: dict = {}
        for a in range(self.accum):
            first = (a * self.world + self.rank) * tc.micro_batch
            batch = self.data.batch(self.phase, self.step, range(first, first + tc.micro_batch), self.device)
            torch.manual_seed(zlib.crc32(f"{tc.seed}/{self.phase}/{self.step}/{a}/{self.rank}".encode()))
            sync = a == self.accum - 1 or self.world == 1
            ctx = self.module.no_sync() if (self.world > 1 and not sync) else _nullcontext()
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

    def val_keys(self) -> list[str]:
        """The keys :meth:`validate` returns for this phase (the metrics CSV's header: its first row has none)."""
        if self.phase == "flow":
            return ["val_loss"]
        keys = ["val_loss", "val_precision", "val_recall", "val_f1", "val_accuracy", "val_match10"]
        return keys + (["val_loss_match"] if self.cfg.encoder.match_weight > 0 else [])

    @torch.no_grad()
    def validate(self, n: int = 64) -> dict:
        """Encoder: overlap precision/recall/F1 on held-out images; flow: the CFM loss there (fixed draws)."""
        from flose.features.overlap import match_recall, overlap_f1

        if not self.data.val_idx:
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
            from tqdm import tqdm

            bar = tqdm(total=self.total, initial=self.step, desc=f"train {self.phase}", unit="step")
        new_file = not self.metrics_path.is_file() or self.step == 0
        fh = open(self.metrics_path, "w" if new_file else "a", newline="") if self.rank == 0 else None
        writer = None
        last: dict = {}
        stopped_by_budget = False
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
                    self._t_call = _agree_max(time.perf_counter() - t_start, self.device, self.world)
                    if self.step < self.total and self.done_fraction() >= 1.0:
                        stopped_by_budget = True
                        break
                if stop_at_step is not None and self.step >= stop_at_step:
                    break
        finally:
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


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


# =============================================================================================== entry point
def load_model(run_dir: str | Path, device="cpu") -> tuple[FloseModel, FloseConfig]:
    """Rebuild the model of a run directory (config.json + encoder/flow safetensors)."""
    run_dir = Path(run_dir)
    p = run_dir / "config.json"
    if not p.is_file():
        raise FloseInputError(p, "not a Flose run directory (config.json missing)", "pass the --out folder of `flose train`")
    cfg = FloseConfig.from_dict(json.loads(p.read_text()))
    model = FloseModel(cfg).to(device)
    for name in PHASES:
        w = run_dir / f"{name}.safetensors"
        if w.is_file():
            load_weights(getattr(model, name if name == "encoder" else "flow"), load_safetensors(w), where=str(w))
    model.eval()
    return model, cfg


def train(cfg: FloseConfig, dataset: str | Path, split: str, run_dir: str | Path, phase: str | None = None,
          max_minutes: float | None = None, resume: bool = False, init: str | Path | None = None,
          progress: bool = True, device: str | None = None, max_images: int | None = None,
          stop_at_step: int | None = None, resume_steps: dict | None = None) -> dict:
    """Train both phases (or one) into ``run_dir``. ``max_minutes`` bounds the whole call: the encoder gets
    ``cfg.train.encoder_budget_share`` of it (after data preparation; cpu 45 %, paper 30 %), the flow the rest;
    each phase's learning-rate schedule is fitted to its minutes (``Trainer.run``), so a budget-stopped run ends
    annealed.

    resume_steps: with ``resume``, new schedule lengths for the saved run, e.g. ``{"steps_flow": 3100}``
    (``flose train --resume --steps-flow N``): the run continues from its checkpoint on a cosine schedule that
    now spans N steps (longer: training goes on; shorter than done: the phase is complete). Everything else
    comes from the run's ``config.json``."""
    t_call = time.perf_counter()
    run_dir = Path(run_dir)
    world, rank, local = _dist_env()
    if device is None:
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    cfg_path = run_dir / "config.json"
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
    data = TrainData(cfg, dataset, split, run_dir, progress=progress and rank == 0, max_images=max_images)
    if rank == 0:
        from flose.pipeline import mesh_fingerprint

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
            budget = max(1.0, share[ph] * _agree_max(left, dev, world))
        tr = Trainer(cfg, model, data, run_dir, ph, dev, progress=progress)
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
    return report


def export_checkpoint(run_dir: str | Path, out_dir: str | Path, half: bool = True) -> dict:
    """Copy what inference needs from a run directory into ``out_dir``: ``config.json``, ``objects.json``,
    ``pca.safetensors`` and the (EMA) weights, stored as float16 when ``half`` (half the size; the model
    computes in float32 after loading). Query features are not copied: the estimator rebuilds them from
    the meshes on first use and caches them. Returns file sizes in bytes."""
    import shutil

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sizes = {}
    for name in ("config.json", "objects.json", "pca.safetensors"):
        if (run_dir / name).is_file():
            shutil.copyfile(run_dir / name, out_dir / name)
            sizes[name] = (out_dir / name).stat().st_size
    for name in PHASES:
        w = load_safetensors(run_dir / f"{name}.safetensors")
        if half:
            w = {k: v.half() if v.is_floating_point() else v for k, v in w.items()}
        save_safetensors(out_dir / f"{name}.safetensors", w, {"phase": name, "dtype": "float16" if half else "float32"})
        sizes[f"{name}.safetensors"] = (out_dir / f"{name}.safetensors").stat().st_size
    return sizes
