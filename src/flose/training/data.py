"""Training data: every instance of a BOP split lifted once, its appearance features computed once, and the
per-step samples drawn from them.

Determinism: every sample of every optimiser step is drawn from ``numpy.random.default_rng([seed, phase, step,
index])`` (which instance, subsampling, augmentation, the flow's t and noise), so a resumed run and a DDP run see
exactly the samples of an uninterrupted single-process run.

The preparation is cached in ``RUN_DIR/cache/`` (safetensors, float32 points and float16 features), keyed by
everything it depends on, so a restarted run does not redo it.

Under torchrun (``torch.distributed`` initialised, W processes) the preparation is split: rank 0 computes the query
features and fits the PCA (``RUN_DIR/pca.safetensors``, the raw query features in ``RUN_DIR/features``), the others
load them after a barrier; each rank lifts the images whose index is its rank modulo W into its own cache shard;
after a second barrier every rank reads all shards back in the one-process order, rank 0 writes the one cache file a
one-process run writes and removes the shards. The result is bit-identical to a one-process preparation.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from pathlib import Path

import numpy as np
import torch

from flose.checkpoint import PHASES, load_safetensors, save_safetensors
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.features.appearance.pca import PCAProjector
from flose.features.appearance.query import query_features
from flose.features.appearance.registry import make_backend
from flose.features.appearance.target import target_features
from flose.flow.cfm import sample_time
from flose.io.bop import BopDataset
from flose.model import collate
from flose.samples import Augment, QuerySet, TargetCloud, check_units, lift_target, make_sample


def _dist() -> tuple[int, int]:
    """(world size, rank) of an initialised torch.distributed group, else (1, 0)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_world_size(), torch.distributed.get_rank()
    return 1, 0


def _barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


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
        world, rank = _dist()
        backend = None
        if cfg.use_appearance:
            backend = make_backend(cfg.appearance)
            # S^Q and the PCA first (it is fitted on S^Q only): each target's features are then projected to
            # F as soon as they are computed, so the raw G-wide features of the whole split never sit in RAM.
            # Under DDP rank 0 computes and saves them, the others read them back
            if rank == 0:
                self._appearance(backend)
            _barrier(world)
            if rank != 0:
                self._appearance(backend, load=True)
        images = []
        for sc in self.ds.scene_ids(self.split):
            for im in self.ds.image_ids(self.split, sc):
                images.append((sc, im))
        if max_images:
            images = images[:max_images]
        order = {k: i for i, k in enumerate(images)}
        images = images[rank::world]  # this rank's share (all of them in one process)
        it = images
        if progress:
            from tqdm import tqdm  # only for the progress bar

            it = tqdm(images, desc=f"lifting {self.split}", unit="img")
        units_bad, units_first = 0, None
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
                try:
                    check_units(tc, self.diameters[g.obj_id])
                except FloseInputError as e:  # one odd instance is skipped; most of them: the units are wrong
                    units_bad += 1
                    units_first = units_first or (self.ds.scene_dir(self.split, sc) / "scene_camera.json", e.problem)
                    continue
                if backend is not None:
                    raw = target_features(backend, fr.rgb, fr.masks_visib[g.gt_id], tc.pixels)
                    tc.features = self.pca.transform(raw).astype(np.float16)
                self.instances.append(dict(scene_id=sc, im_id=im, gt_id=g.gt_id, obj_id=g.obj_id, R=g.R, t=g.t,
                                           val=_is_val(sc, im, cfg.train.val_fraction)))
                self.clouds.append(tc)
        if units_bad >= 3 and units_bad > len(self.clouds):
            raise FloseInputError(units_first[0], f"{units_bad} of {units_bad + len(self.clouds)} training instances "
                                  f"disagree with their diameters (first: {units_first[1]})",
                                  "fix depth_scale (depth_mm = png * depth_scale) or the models_info.json diameters; "
                                  "`flose check DATASET` shows which")
        if world == 1:
            if self.clouds:
                self._save_cache(cache)
                # train on exactly what a restarted run will read back (float32 points, float16 features)
                self.instances, self.clouds = [], []
                self._load_cache(cache)
            return
        shards = [cache.with_name(f"{cache.stem}.rank-{r}-of-{world}{cache.suffix}") for r in range(world)]
        self._save_cache(shards[rank], allow_empty=True)
        _barrier(world)
        self.instances, self.clouds = [], []
        for sh in shards:
            self._load_cache(sh)
        # the one-process order: by image (a stable sort keeps an image's instances in their GT order)
        keep = sorted(range(len(self.instances)),
                      key=lambda i: order[(self.instances[i]["scene_id"], self.instances[i]["im_id"])])
        self.instances = [self.instances[i] for i in keep]
        self.clouds = [self.clouds[i] for i in keep]
        if rank == 0 and self.clouds:
            self._save_cache(cache)  # a restart (with any number of processes) reads the one-process cache
        _barrier(world)
        if rank == 0:
            for sh in shards:
                sh.unlink(missing_ok=True)

    def _appearance(self, backend, load: bool = False) -> None:
        """Query features per object (multi-view, cached), the PCA fitted on S^Q only and applied to S^Q
        (``self.pca`` then projects every S^T, in ``_prepare``). ``load``: the PCA and the query features that
        another process (DDP rank 0) computed and saved are read back, nothing is fitted or written."""
        feat_dir = self.run_dir / "features"
        sq = {}
        for o, qs in self.query.items():
            sq[o] = query_features(backend, qs.model, qs.points, n_views=self.cfg.appearance_views, cache_dir=feat_dir).features
        if load:
            pca = PCAProjector.load(self.run_dir / "pca.safetensors")
        else:
            pca = PCAProjector(self.cfg.feat_dim).fit([sq[o] for o in self.obj_ids])
            pca.save(self.run_dir / "pca.safetensors")
        self.pca = pca
        for o, qs in self.query.items():
            qs.features = pca.transform(sq[o]).astype(np.float16)

    def _save_cache(self, path: Path, allow_empty: bool = False) -> None:
        if not self.clouds:
            if allow_empty:  # a DDP rank whose images had no instances: an empty shard
                save_safetensors(path, {"offsets": torch.zeros(1, dtype=torch.int64),
                                        "ids": torch.zeros(0, 5, dtype=torch.int64)})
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
            pca = PCAProjector.from_arrays(self.cfg.feat_dim, d["pca_mean"].numpy(), d["pca_components"].numpy(),
                                           d["pca_explained_variance"].numpy())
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
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    return float(sample_time(1, g, kind="u_shaped", clamp=(lo, 1.0), a=a)[0])
