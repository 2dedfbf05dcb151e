"""Training data: every instance of a BOP split lifted once into on-disk shards, its appearance features computed
once, and the per-step samples drawn from them, one instance read from disk per sample.

Determinism: every sample of every optimiser step is drawn from ``numpy.random.default_rng([seed, phase, step,
index])`` (which instance, subsampling, augmentation, the flow's t and noise), so a resumed run, a DDP run and a
run whose samples are built by DataLoader workers (:mod:`flose.training.loader`) see exactly the samples of an
uninterrupted single-process run.

Storage (:mod:`flose.training.shards`): the lifted targets go to ``RUN_DIR/cache/targets_SPLIT_KEY/`` in shards of
``images_per_shard`` images (float32 points, normals and edge distances, int32 pixels, float16 features), each
written atomically with a completion marker, plus an index (instance -> shard, start, length, ids, R, t). ``KEY``
hashes every setting the targets depend on and the format version; a file of another key is refused. In RAM
:class:`TrainData` keeps only the index (about 170 bytes per instance) and the query sets: ``sample`` reads one
instance's arrays from its shard (a memory map of exactly its rows, unmapped after the copy), so the trainer's
memory does not grow with the dataset.

Resumable: a killed preparation leaves finished shards (file + marker); the next run prepares only the others.

Under torchrun (``torch.distributed`` initialised, W processes) the preparation is split: rank 0 computes the query
features and fits the PCA (``RUN_DIR/pca.safetensors``, the raw query features in ``RUN_DIR/features``, the
projected ones in the cache's ``query.safetensors``), the others load them after a barrier; rank r prepares the
shards r, r + W, ... (no rank prepares another's); after a second barrier rank 0 writes the index, and after a third
every rank reads it. The shards do not depend on W: the files are those of a one-process preparation.
"""

from __future__ import annotations

import hashlib
import json
import zlib
from pathlib import Path

import numpy as np
import torch

import flose.training.shards as sh
from flose.checkpoint import PHASES
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.features.appearance.pca import PCAProjector
from flose.features.appearance.query import query_features
from flose.features.appearance.registry import make_backend
from flose.features.appearance.target import target_features_batch
from flose.flow.cfm import sample_time
from flose.io.bop import BopDataset
from flose.model import collate
from flose.samples import Augment, QuerySet, check_units, lift_target, make_sample, partial_turn, turn_target

#: images per shard file (a cache setting: part of the key)
IMAGES_PER_SHARD = 32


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
    """The instances of a BOP split, lifted into on-disk shards (prepared here unless cached), read per sample.

    In RAM: ``ids`` (n, 5) int64 (scene_id, im_id, gt_id, obj_id, val), ``R`` (n, 3, 3) and ``t`` (n, 3) float64
    (GT poses, mm), ``loc`` (n, 3) int64 (shard, start, length), ``train_idx`` / ``val_idx`` (int64 arrays into
    them) and the query sets (about 170 bytes per instance; no cloud). ``images_per_shard``: the shard size (in
    the cache key). ``fit_pca``: fit the appearance PCA on this data even when the run has a ``pca.safetensors`` (a
    fresh training into an old run folder); by default a run's basis, part of its model, is kept.
    """

    def __init__(self, cfg: FloseConfig, dataset: str | Path, split: str, run_dir: str | Path, progress: bool = True,
                 obj_ids: list[int] | None = None, max_images: int | None = None,
                 images_per_shard: int = IMAGES_PER_SHARD, fit_pca: bool = False):
        self.cfg, self.split = cfg, split
        self.fit_pca = bool(fit_pca)
        self.ds = BopDataset(dataset)
        self.run_dir = Path(run_dir)
        self.images_per_shard = int(images_per_shard)
        info = self.ds.models_info
        self.obj_ids = sorted(obj_ids or info)
        self.diameters = {o: info[o].diameter for o in self.obj_ids}
        self.query = {o: QuerySet.build(self.ds.model(o), info[o].diameter, cfg.query_points, seed=cfg.train.seed)
                      for o in self.obj_ids}
        self.key = self.cache_key(max_images)
        self.cache = self.run_dir / "cache" / f"targets_{split}_{self.key}"
        self._prepare(progress, max_images)
        self.reader = sh.ShardReader(self.cache)
        val = self.ids[:, 4].astype(bool)
        self.train_idx, self.val_idx = np.nonzero(~val)[0], np.nonzero(val)[0]
        if not len(self.train_idx):
            raise FloseInputError(self.ds.root / split, "no training instances",
                                  f"need GT instances with visib_fract >= {cfg.min_visib_fract} and >= {cfg.min_px} px")
        self.augment = Augment()

    @property
    def n_instances(self) -> int:
        return len(self.ids)

    # ---- preparation
    def cache_key(self, max_images) -> str:
        """Hash of everything the prepared targets depend on (settings, dataset, shard size, format version)."""
        c = self.cfg
        key = json.dumps({"v": 1, "root": str(self.ds.root.resolve()), "split": self.split, "objs": self.obj_ids,
                          "min_visib": c.min_visib_fract, "min_px": c.min_px, "app": c.appearance if c.use_appearance else None,
                          "views": c.appearance_views, "qp": c.query_points, "seed": c.train.seed, "max_images": max_images,
                          "val": c.train.val_fraction, "feat_dim": c.feat_dim, "format": sh.FORMAT,
                          "images_per_shard": self.images_per_shard})
        return hashlib.sha256(key.encode()).hexdigest()[:16]

    def _images(self, max_images: int | None) -> list[tuple[int, int]]:
        images = [(sc, im) for sc in self.ds.scene_ids(self.split) for im in self.ds.image_ids(self.split, sc)]
        return images[:max_images] if max_images else images

    def _prepare(self, progress: bool, max_images: int | None) -> None:
        found = sh.read_index(self.cache, self.key)
        if found is None:
            world, rank = _dist()
            images = self._images(max_images)
            k = self.images_per_shard
            n_shards = (len(images) + k - 1) // k
            mine = [s for s in range(rank, n_shards, world) if sh.shard_done(self.cache, s, self.key) is None]
            backend = make_backend(self.cfg.appearance) if self.cfg.use_appearance else None
            if backend is not None:
                # S^Q and the PCA first (it is fitted on S^Q only): each target's features are projected to F as
                # soon as they are computed. Rank 0 computes (or, resuming, reads) them, the others read them back
                if rank == 0:
                    self._appearance(backend)
                _barrier(world)
                if rank != 0:
                    self._appearance(backend, load=True)
            todo = [(s, images[s * k:(s + 1) * k]) for s in mine]
            if progress:
                from tqdm import tqdm  # only for the progress bar

                todo = tqdm(todo, desc=f"lifting {self.split} ({k} img/shard)", unit="shard")
            for s, ims in todo:
                self._prepare_shard(s, ims, backend)
            _barrier(world)
            if rank == 0:
                sh.write_index(self.cache, self.key, n_shards)
            _barrier(world)
            found = sh.read_index(self.cache, self.key)
        d, meta = found
        self.ids, self.R, self.t = d["ids"].reshape(-1, 5), d["R"].reshape(-1, 3, 3), d["t"].reshape(-1, 3)
        self.loc = np.stack([d["shard"], d["start"], d["length"]], 1).astype(np.int64)
        for o, qs in self.query.items():
            if f"query_features_{o}" in d:
                qs.features = d[f"query_features_{o}"]
        if "pca_mean" in d and (self.fit_pca or not (self.run_dir / "pca.safetensors").is_file()):
            PCAProjector.from_arrays(self.cfg.feat_dim, d["pca_mean"], d["pca_components"],
                                     d["pca_explained_variance"]).save(self.run_dir / "pca.safetensors")
        bad, kept = int(meta.get("units_bad", 0)), len(self.ids)
        if bad >= 3 and bad > kept:
            first = meta.get("units_first", "")
            raise FloseInputError(self.ds.root / self.split, f"{bad} of {bad + kept} training instances "
                                  f"disagree with their diameters (first: {first})",
                                  "fix depth_scale (depth_mm = png * depth_scale) or the models_info.json diameters; "
                                  "`flose check DATASET` shows which")

    def _prepare_shard(self, s: int, images: list[tuple[int, int]], backend) -> None:
        """Lift the instances of ``images`` (appearance features in one backend call per image) into shard s."""
        cfg = self.cfg
        sh.remove_stale(self.cache, s)
        clouds, rows = [], []
        units_bad, units_first = 0, None
        for sc, im in images:
            gts = [g for g in self.ds.scene_gt(self.split, sc).get(im, []) if g.obj_id in self.query
                   and (g.visib_fract is None or g.visib_fract >= cfg.min_visib_fract)
                   and (g.px_count_visib is None or g.px_count_visib >= cfg.min_px)]
            if not gts:
                continue
            fr = self.ds.frame(self.split, sc, im, rgb=backend is not None, depth=True, masks="mask_visib")
            kept = []
            for g in gts:
                try:
                    tc = lift_target(fr.depth, fr.camera.K, fr.masks_visib[g.gt_id], min_points=cfg.min_px // 2)
                except FloseInputError:
                    continue  # too few valid depth pixels: not a useful training sample
                try:
                    check_units(tc, self.diameters[g.obj_id])
                except FloseInputError as e:  # one odd instance is skipped; most of them: the units are wrong
                    units_bad += 1
                    units_first = units_first or f"{self.ds.scene_dir(self.split, sc) / 'scene_camera.json'}: {e.problem}"
                    continue
                kept.append((g, tc))
            if backend is not None and kept:
                raw = target_features_batch(backend, fr.rgb, [fr.masks_visib[g.gt_id] for g, _ in kept],
                                            [tc.pixels for _, tc in kept])
                for (_, tc), f in zip(kept, raw):
                    tc.features = self.pca.transform(f).astype(np.float16)
            for g, tc in kept:
                rows.append(dict(scene_id=sc, im_id=im, gt_id=g.gt_id, obj_id=g.obj_id, R=g.R, t=g.t,
                                 val=_is_val(sc, im, cfg.train.val_fraction)))
                clouds.append(tc)
        sh.write_shard(self.cache, s, self.key, clouds, rows, len(images), units_bad, units_first)

    def _appearance(self, backend, load: bool = False) -> None:
        """Query features per object (multi-view, cached), the PCA fitted on S^Q only and applied to S^Q
        (``self.pca`` then projects every S^T); a run's own ``pca.safetensors`` is kept unless ``fit_pca``.
        ``load``: the PCA and the query features that another process
        (DDP rank 0) computed and saved are read back, nothing is fitted or written. A resumed preparation reads
        the cache's own ``query.safetensors`` (the basis its finished shards were projected with)."""
        q = sh.read_query(self.cache, self.key)
        if q is None and load:
            raise FloseInputError(self.cache / "query.safetensors", "rank 0 wrote no query features", "rerun")
        if q is None:
            feat_dir = self.run_dir / "features"
            sq = {o: query_features(backend, qs.model, qs.points, n_views=self.cfg.appearance_views,
                                    cache_dir=feat_dir).features for o, qs in self.query.items()}
            pca_file = self.run_dir / "pca.safetensors"
            if pca_file.is_file() and not self.fit_pca:
                # the run's basis is part of its model: a second phase, a rebuilt cache or another dataset (an
                # evaluation on a split with fewer objects) projects with it; refitting would overwrite the model
                pca = PCAProjector.load(pca_file)
            else:
                pca = PCAProjector(self.cfg.feat_dim).fit([sq[o] for o in self.obj_ids])  # saved below
            sh.write_query(self.cache, self.key, {o: pca.transform(sq[o]) for o in self.query}, pca)
            q = sh.read_query(self.cache, self.key)
        self.pca = PCAProjector.from_arrays(self.cfg.feat_dim, q["pca_mean"].numpy(), q["pca_components"].numpy(),
                                            q["pca_explained_variance"].numpy())
        if not load and (self.fit_pca or not (self.run_dir / "pca.safetensors").is_file()):
            self.pca.save(self.run_dir / "pca.safetensors")
        for o, qs in self.query.items():
            qs.features = q[f"query_features_{o}"].numpy()

    # ---- sampling
    def instance(self, k: int):
        """(row, TargetCloud) of instance k: the row a dict (scene_id, im_id, gt_id, obj_id, R, t, val); the
        cloud read from its shard (:meth:`flose.training.shards.ShardReader.read`)."""
        sc, im, gid, oid, val = (int(v) for v in self.ids[k])
        row = dict(scene_id=sc, im_id=im, gt_id=gid, obj_id=oid, R=self.R[k], t=self.t[k], val=bool(val))
        return row, self.reader.read(*self.loc[k])

    def sample(self, phase: str, step: int, index: int, val: bool = False):
        """Sample ``index`` of optimiser step ``step`` (a PointSample with ``meta`` flow_t and noise (2N, 3))."""
        pool = self.val_idx if val else self.train_idx
        rng = np.random.default_rng([self.cfg.train.seed, PHASES.index(phase) + (10 if val else 0), step, index])
        k = int(pool[int(rng.integers(len(pool)))])
        x, tc = self.instance(k)
        s = make_sample(self.query[x["obj_id"]], tc, self.cfg.n_points, rng, x["R"], x["t"],
                        None if val else self.augment, self.cfg.eps_frac)
        tr = self.cfg.train
        # validation keeps the u-shaped law: held-out losses of runs trained with other laws stay comparable
        s.meta["flow_t"] = flow_time(rng, "u_shaped" if val else tr.time_dist)
        s.meta["noise"] = rng.standard_normal((2 * self.cfg.n_points, 3)).astype(np.float32)
        w = 0.0 if val else curriculum_weight(phase, step, tr.steps_flow, tr.rot_curriculum)
        if w > 0.0:
            turn_target(s, partial_turn(x["R"], w))
        return s

    def batch(self, phase: str, step: int, indices: range, device, val: bool = False) -> dict:
        return collate_batch([self.sample(phase, step, i, val) for i in indices], self.cfg.feat_dim, device)

    def forget_handles(self) -> None:
        """Drop the parsed shard headers and the query meshes' ray-casting scenes (a forked worker makes its own)."""
        self.reader.reset()
        for qs in self.query.values():
            qs._scene = None


def collate_batch(samples: list, feat_dim: int, device="cpu") -> dict:
    """:func:`flose.model.collate` of the samples plus ``flow_t`` (B,) and ``noise`` (B, 2N, 3) float32."""
    b = collate(samples, feat_dim, device)
    b["flow_t"] = torch.tensor([s.meta["flow_t"] for s in samples], dtype=torch.float32, device=device)
    b["noise"] = torch.as_tensor(np.stack([s.meta["noise"] for s in samples]), device=device)
    return b


def flow_time(rng: np.random.Generator, kind: str = "u_shaped", a: float = 4.0, lo: float = 0.01) -> float:
    """One training time t in [lo, 1] from ``kind`` (:data:`flose.flow.cfm.TIME_DISTS`; u_shaped with ``a``,
    logit_normal with mean 0 and std 1), drawn by ``flose.flow.cfm.sample_time`` from a generator seeded by
    ``rng`` (one draw of ``rng`` whatever the law, so the rest of the sample does not depend on it)."""
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    return float(sample_time(1, g, kind=kind, clamp=(lo, 1.0), a=a)[0])


def curriculum_weight(phase: str, step: int, total: int, ramp: float) -> float:
    """Share w in [0, 1] of the rotation curriculum's turn toward the model frame at optimiser ``step`` of a
    phase of ``total`` steps (``TrainConfig.rot_curriculum`` = ``ramp``): 1 at step 0, falling linearly to 0 at
    step ``ramp * total`` and 0 after; always 0 outside the flow phase or with ``ramp`` <= 0. A function of
    (phase, step) alone, so resumed and DDP runs see the samples of an uninterrupted one."""
    if phase != "flow" or ramp <= 0.0 or total <= 0:
        return 0.0
    return max(0.0, 1.0 - step / (ramp * total))
