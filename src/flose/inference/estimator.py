"""The pose estimator: one RGB-D observation of a known object -> its 6D pose (the paper's steps 1-9), as
orchestration of the stages; each stage lives in its own module.

==============  ============================================================================================
stage           what happens (times are reported per object under these names)
==============  ============================================================================================
``lift``        mask pixels with valid depth -> target cloud T (camera frame, mm) + normals
                (:func:`flose.inference.stages.lift_request`)
``appearance``  frozen appearance backend on the barycentre crop -> S^T (PCA to F); S^Q per object is
                computed once (multi-view renders) and cached on disk (:mod:`flose.features.appearance`)
``encoder``     overlap-aware encoder Phi on (Q, T) -> O; fusion F = norm(norm(O) + norm(S)); the flow's
                condition (features + positional encoding) is prepared once per object (:mod:`flose.model`)
``flow``        K Euler steps from noise (t = 1) to data (t = 0) -> T_hat, T in the model frame
                (a :class:`Proposer`; :class:`FlowProposer` by default)
``solver``      RANSAC (minimal sets of 3, Kabsch) on (T, T_hat) + ICP of T against the model, then inverted
                (:func:`flose.registration.solve_pose_batch`)
``verify``      one hypothesis per object (:mod:`flose.inference.selection`); with ``refine``: the best ones
                and their 180-degree turns refined on the dense target cloud and chosen again
==============  ============================================================================================

All requests of one :meth:`PoseEstimator.estimate` call go through the networks as one batch, through the solver
as one batched RANSAC and ICP, and through the refinement as one batched ICP.
"""

from __future__ import annotations

import hashlib
import os
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from flose.checkpoint import checkpoint_digest, load_checkpoint, same_backend, read_objects
from flose.errors import FloseInputError, import_open3d
from flose.features.appearance.pca import PCAProjector
from flose.features.appearance.query import query_features
from flose.features.appearance.registry import make_backend
from flose.features.appearance.target import target_features
from flose.geometry.mesh import mesh_fingerprint
from flose.inference.config import InferenceConfig
from flose.inference.selection import DenseRefiner, Hypothesis, ObjectView, PreparedObject, choose, make_selector
from flose.inference.stages import lift_request
from flose.inference.types import STAGES, PoseEstimate, PoseRequest
from flose.model import collate
from flose.registration import solve_pose_batch
from flose.registration.types import ModelIndex
from flose.samples import PointSample, QuerySet, make_sample
from flose.types import ObjectModel

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "default_model"


class Proposer(Protocol):
    """Where T_hat comes from: ``(batch, cond, samples, requests) -> (B, N, 3)`` float32 in each sample's normalised
    query frame (one row per sample; ``requests[b]`` is the request of ``samples[b]``). The flow model is the one
    used for poses; diagnostics (an oracle, a null proposal) implement the same call."""

    def __call__(self, batch: dict, cond, samples: list[PointSample], requests: list[PoseRequest]) -> np.ndarray: ...


#: On a CPU the flow runs over at most this many points (samples x 2N) per forward pass: the activations then stay
#: in the caches (the same T_hat as one pass; measured in docs/speed.md#flow).
CPU_FLOW_POINTS = 4096


class FlowProposer:
    """K-step Euler sampling of the flow model (noise drawn on the CPU from ``seed``, the same on every device)."""

    def __init__(self, model, steps: int, seed: int):
        self.model, self.steps, self.seed = model, int(steps), int(seed)

    def __call__(self, batch, cond, samples, requests) -> np.ndarray:
        g = torch.Generator(device="cpu").manual_seed(self.seed)
        q = batch["q"]
        chunk = max(1, CPU_FLOW_POINTS // (2 * q.shape[1])) if q.device.type == "cpu" else None
        return self.model.sample(batch, self.steps, generator=g, cond=cond, chunk=chunk).float().cpu().numpy()


def _resolve_device(name: str) -> torch.device:
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise FloseInputError(None, f"unknown device {name!r}", "use cpu, cuda or cuda:N", field="device") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FloseInputError(None, "device cuda requested but torch sees no CUDA GPU",
                              "use --device cpu, or install the CUDA build of torch (see the README)", field="device")
    if dev.type not in ("cpu", "cuda"):
        raise FloseInputError(None, f"device {name!r} is not supported", "use cpu or cuda", field="device")
    return dev


class PoseEstimator:
    """A trained Flose model ready to estimate poses.

    checkpoint: a ``flose train`` run directory, or None for the packaged default (:data:`DEFAULT_CHECKPOINT`).
    config: the inference settings (:class:`~flose.inference.config.InferenceConfig`; default: the ``accurate``
    preset). cache_dir: where per-object query features are cached (default: ``RUN/features`` when writable, else
    ``~/.cache/flose/features``). allow_unseen: run on meshes the checkpoint was not trained on. proposer: replaces
    the flow sampling (diagnostics; see :class:`Proposer`). appearance: the checkpoint's appearance backend at
    another location (e.g. ``dinov2:/my/weights/dinov2-giant`` for a model trained with ``dinov2:/their/dir``); it
    must name the same backend.
    """

    def __init__(self, checkpoint: str | Path | None = None, config: InferenceConfig | None = None, *,
                 cache_dir: str | Path | None = None, allow_unseen: bool = False, proposer: Proposer | None = None,
                 appearance: str | None = None):
        cfg = config if config is not None else InferenceConfig()
        if not isinstance(cfg, InferenceConfig):
            raise TypeError(f"config must be an InferenceConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.device = _resolve_device(cfg.device)
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        # the stages' libraries load here, not inside the first image's timed stages (Open3D alone ~1 s)
        import_open3d()
        import scipy.ndimage  # noqa: F401
        import scipy.spatial  # noqa: F401

        self.run_dir = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        if checkpoint is None and not (self.run_dir / "config.json").is_file():
            raise FloseInputError(self.run_dir, "the packaged default checkpoint is missing",
                                  "reinstall flose, or pass --checkpoint RUN_DIR of a `flose train` run")
        self.model, self.cfg = load_checkpoint(self.run_dir, device=self.device)
        self.model.eval()
        self.n_points = int(cfg.points) if cfg.points is not None else int(self.cfg.n_points)
        self.allow_unseen = allow_unseen
        self.backend = self.pca = None
        if self.cfg.use_appearance:
            spec = self.cfg.appearance if appearance is None else same_backend(self.cfg.appearance, appearance,
                                                                               self.run_dir / "config.json")
            self.backend = make_backend(spec)
            self.pca = PCAProjector.load(self.run_dir / "pca.safetensors")
        elif cfg.select == "depth+appearance":
            raise FloseInputError(self.run_dir / "config.json", "select='depth+appearance' needs appearance features, "
                                  "but this checkpoint was trained without them", "use select='depth'", field="select")
        self.selector = make_selector(cfg.select)
        self.refiner = (DenseRefiner(cfg.refine, cfg.flips, cfg.solver_params, cfg.seed, cfg.refine_points,
                                     cfg.refine_iterations, cfg.refine_merge, cfg.refine_exit)
                        if cfg.refine else None)
        self.proposer = proposer if proposer is not None else FlowProposer(self.model, cfg.steps, cfg.seed)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self._default_cache()
        info = read_objects(self.run_dir)
        self.trained_fingerprints = {v: int(k) for k, v in info.get("fingerprints", {}).items()}
        self._objects: dict[str, PreparedObject] = {}

    @property
    def solver(self) -> str:
        return self.config.solver

    def checkpoint_digest(self) -> str:
        """:func:`flose.checkpoint.checkpoint_digest` of the loaded run (computed once)."""
        if not hasattr(self, "_digest"):
            self._digest = checkpoint_digest(self.run_dir)
        return self._digest

    def object_id(self, model: ObjectModel) -> int | None:
        """The obj_id the checkpoint was trained on this mesh under, or None."""
        return self.trained_fingerprints.get(mesh_fingerprint(model))

    def _default_cache(self) -> Path:
        # a training run caches in RUN/features; the packaged checkpoint (and read-only runs) in the user cache
        d = self.run_dir / "features"
        if self.run_dir.resolve() != DEFAULT_CHECKPOINT.resolve():
            try:
                d.mkdir(parents=True, exist_ok=True)
                if os.access(d, os.W_OK):
                    return d
            except OSError:
                pass
        key = hashlib.sha256(str(self.run_dir.resolve()).encode()).hexdigest()[:12]
        return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "flose" / "features" / key

    # ---- query side (once per mesh)
    def covers(self, model: ObjectModel) -> bool:
        """True when the checkpoint was trained on this exact mesh (always True for runs without fingerprints)."""
        return not self.trained_fingerprints or mesh_fingerprint(model) in self.trained_fingerprints

    def prepare_object(self, model: ObjectModel, diameter: float) -> PreparedObject:
        """Dense query sample, its appearance features (cached on disk) and the ICP index, once per mesh."""
        fp = mesh_fingerprint(model)
        if fp in self._objects:
            return self._objects[fp]
        if self.trained_fingerprints and fp not in self.trained_fingerprints and not self.allow_unseen:
            raise FloseInputError(model.path, f"object {model.obj_id}: this checkpoint ({self.run_dir}) was not trained "
                                  "on this mesh", "train one on your objects: `flose synth --models DIR --out DATA`, then "
                                  "`flose train --dataset DATA --out RUN`, then `flose predict --checkpoint RUN` "
                                  "(or pass --allow-unseen to try anyway)")
        qs = QuerySet.build(model, diameter, self.cfg.query_points, seed=self.cfg.train.seed)
        if self.backend is not None:
            raw = query_features(self.backend, model, qs.points, n_views=self.cfg.appearance_views,
                                 cache_dir=self.cache_dir).features
            qs.features = self.pca.transform(raw).astype(np.float32)
        obj = PreparedObject(qs, ModelIndex.of(qs.points, qs.normals))
        self._objects[fp] = obj
        return obj

    # ---- the pipeline
    def estimate(self, requests: list[PoseRequest]) -> list[PoseEstimate]:
        """Estimate every request (one batch through the networks, the solver and the refinement)."""
        if not requests:
            return []
        n, H = len(requests), self.config.hypotheses
        times = {k: 0.0 for k in STAGES}
        t0 = time.perf_counter()
        objs = [self.prepare_object(r.model, r.diameter) for r in requests]
        prep = time.perf_counter() - t0  # query side: ~0 once cached
        ta = time.perf_counter()
        clouds, errors = [], {}
        for i, r in enumerate(requests):
            try:
                clouds.append(lift_request(r))
            except FloseInputError as e:
                errors[i] = e.problem
                clouds.append(None)
        times["lift"] = time.perf_counter() - ta
        ta = time.perf_counter()
        if self.backend is not None:
            for r, tc in zip(requests, clouds):
                if tc is None:
                    continue
                if r.rgb is None:
                    raise FloseInputError(None, "this model uses appearance features but the request has no RGB image",
                                          "pass rgb, or use a checkpoint trained with --no-appearance")
                tc.features = self.pca.transform(target_features(self.backend, r.rgb, tc.mask, tc.pixels)).astype(np.float32)
        times["appearance"] = time.perf_counter() - ta
        valid = [i for i in range(n) if clouds[i] is not None]
        results: list[PoseEstimate | None] = [None] * n
        if valid:
            views = [ObjectView(requests[i], clouds[i], objs[i], i) for i in valid]
            hyps = self._hypotheses(views, times)
            tv = time.perf_counter()
            if self.refiner is not None:
                picks = self.refiner.refine(self.selector, views, hyps)
            else:
                picks = [cand[choose(self.selector, view, cand)] if H > 1 else cand[0] for view, cand in zip(views, hyps)]
            for view, pick in zip(views, picks):
                results[view.index] = self._estimate_of(view, pick)
            times["verify"] = time.perf_counter() - tv
        per = {k: v / max(1, len(valid)) for k, v in times.items()}
        per["lift"] = times["lift"] / n
        total = time.perf_counter() - t0
        for i in range(n):
            if results[i] is None:
                results[i] = PoseEstimate.failed(requests[i], errors.get(i, "no pose"))
            results[i].times = {**per, "query_prep": prep / n, "total": total / n}
        return results

    def _hypotheses(self, views: list[ObjectView], times: dict) -> list[list[Hypothesis]]:
        """The H solver results of every object: subsample, condition, flow samples, batched solver."""
        cfg, H = self.config, self.config.hypotheses
        redraw = cfg.draws == "per-hypothesis" and H > 1
        samples = []
        for v in views:
            if redraw:  # hypothesis h of object i: its own subsample of T and Q
                samples.extend(make_sample(v.obj.qs, v.cloud, self.n_points, np.random.default_rng([cfg.seed, v.index, h]))
                               for h in range(H))
            else:
                samples.append(make_sample(v.obj.qs, v.cloud, self.n_points, np.random.default_rng([cfg.seed, v.index])))
        batch = collate(samples, self.cfg.feat_dim, self.device)
        amp = torch.autocast(self.device.type, dtype=torch.bfloat16) if cfg.precision == "bf16" else nullcontext()
        with torch.no_grad(), amp:
            te = time.perf_counter()
            # once per object, shared by its H flow samples (per-hypothesis draws: once per sample)
            cond = self.model.condition(batch)
            if H > 1 and not redraw:
                cond = cond.repeat(H)
                batch = {k: v.repeat_interleave(H, 0) if torch.is_tensor(v) else v for k, v in batch.items()}
                samples = [s for s in samples for _ in range(H)]
            times["encoder"] = time.perf_counter() - te
            tf = time.perf_counter()
            t_hat = self.proposer(batch, cond, samples, [v.request for v in views for _ in range(H)])
            t_hat = np.asarray(t_hat, dtype=np.float32)  # float32 whatever the autocast dtype
            times["flow"] = time.perf_counter() - tf
        ts = time.perf_counter()
        items, diams, T_mm = [], [], {}
        for j, v in enumerate(views):
            for h in range(H):
                s = samples[j * H + h]
                if id(s) not in T_mm:  # shared draws: one T per object
                    T_mm[id(s)] = s.norm.target_to_mm(s.t)
                items.append((T_mm[id(s)], s.norm.query_to_mm(t_hat[j * H + h]), v.obj.index))
                diams.append(v.request.diameter)
        sols = solve_pose_batch(items, cfg.solver, params=cfg.solver_params, diameters=diams)
        times["solver"] = time.perf_counter() - ts
        return [[Hypothesis(sols[j * H + h], h, items[j * H + h][0], items[j * H + h][1]) for h in range(H)]
                for j in range(len(views))]

    def _estimate_of(self, view: ObjectView, pick: Hypothesis) -> PoseEstimate:
        """The estimate of one object from its kept hypothesis; the score is its depth check whatever the selection."""
        sol = pick.pose
        R, t = sol.model_to_camera()
        check = pick.depth_check(view)
        look = pick.appearance_check(view) if self.config.select == "depth+appearance" else float("nan")
        message = sol.message
        ok = sol.ok and bool(np.isfinite(R).all() and np.isfinite(t).all())
        if ok and not t[2] > 0:  # behind the camera: not a pose of a visible object
            ok, message = False, f"the pose puts the object behind the camera (t_z = {float(t[2]):.1f} mm)"
        if not ok:
            status = "failed"
            if sol.ok:  # refused here: no pose, as for a solver failure
                R, t = np.eye(3), np.zeros(3)
        elif check < self.config.low_confidence:
            status = "low_confidence"
        else:
            status = "ok"
        return PoseEstimate(
            obj_id=int(view.request.model.obj_id), R=R, t=t,
            score=check * float(view.request.score) if ok else 0.0, status=status, message=message,
            inlier_ratio=float(sol.inlier_ratio), fitness=float(sol.fitness), times={}, T_mm=pick.T_mm,
            T_hat_mm=pick.T_hat_mm, key=view.request.key, check=check, appearance=look)
