"""Inference: one RGB-D observation of a known object -> its 6D pose (the paper's steps 1-9).

:class:`PoseEstimator` holds a trained model (a run directory of ``flose train``, or the checkpoint that
ships with the package) and turns :class:`PoseRequest` s into :class:`PoseEstimate` s:

==============  ============================================================================================
stage           what happens (times are reported per object under these names)
==============  ============================================================================================
``lift``        mask pixels with valid depth -> target cloud T (camera frame, mm) + normals
``appearance``  frozen appearance backend on the barycentre crop -> S^T (PCA to F); S^Q per object is
                computed once (multi-view renders) and cached on disk
``encoder``     overlap-aware encoder Phi on (Q, T) -> O; fusion F = norm(norm(O) + norm(S)); the flow's
                condition (features + positional encoding) is prepared once per object
``flow``        K Euler steps from noise (t = 1) to data (t = 0) -> T_hat, T in the model frame
``solver``      RANSAC (minimal sets of 3, Kabsch) on (T, T_hat) + ICP of T against the model, then inverted
``verify``      (several hypotheses, or ``refine`` > 0; beyond the paper) choose one hypothesis per object;
                with ``refine``: the best ones and their 180-degree turns refined on the dense target cloud
                and chosen again
==============  ============================================================================================

All requests given to one :meth:`PoseEstimator.estimate` call go through the networks as one batch and
through the solver as one batched RANSAC. Poses follow ``flose.conventions``: model -> camera, mm.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from flose.errors import FloseInputError
from flose.checkpoint import load_checkpoint
from flose.features.appearance.pca import PCAProjector
from flose.features.appearance.query import query_features
from flose.features.appearance.registry import make_backend
from flose.features.appearance.target import target_features
from flose.geometry.mesh import mesh_fingerprint
from flose.geometry.render import ModelScene
from flose.geometry.rigid import invert
from flose.model import collate
from flose.registration import solve_pose_batch
from flose.registration.icp import IcpJob, icp_batch
from flose.registration.types import ModelIndex, PoseResult, SolverParams
from flose.registration.verify import (
    APPEARANCE_WEIGHT,
    DepthObservation,
    appearance_agreement,
    depth_consistency,
    principal_axes,
    turned_poses,
)
from flose.samples import QuerySet, lift_target, make_sample
from flose.types import Camera, ObjectModel

STAGES = ("lift", "appearance", "encoder", "flow", "solver", "verify")
#: Hypothesis selections of :class:`PoseEstimator` (``select=``).
SELECTS = ("fitness", "depth", "depth+appearance")
#: observed points (inside the mask, evenly strided) the appearance agreement averages over (select="depth+appearance")
APPEARANCE_POINTS = 1024
#: target points (inside the mask) of the dense refinement (``refine``); measured 1024 ~ 2048 in AR
REFINE_POINTS = 1024
#: ICP of the dense refinement: point-to-plane converges in ~10-30 iterations from a near pose; the cap stops
#: the turned poses that lead nowhere (measured by changing this cap, demo's synthetic split, K=2 N=128 H=16
#: refine 4: 50 keeps the AR of 3000, 0.929 vs 0.931, at a fifth of the time per object)
REFINE_ICP = {"icp_mode": "point_to_plane", "icp_iterations": 50}
DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "assets" / "default_model"


@dataclass
class PoseRequest:
    """One object instance to estimate (the typed input of the pipeline).

    depth: (H, W) float32 **mm** (0 = missing; multiply a BOP depth PNG by ``camera.depth_scale`` first, as
        :meth:`flose.io.bop.BopDataset.frame` does). rgb: (H, W, 3) uint8 or None (needed by the
        appearance features unless the model was trained without them).
    camera: intrinsics K (3x3, px). model: the object's mesh (mm); diameter in mm.
    mask: (H, W) bool visible-object mask, or None with ``box`` = (x, y, w, h) px: the mask is then the box's
        pixels whose depth is within half a diameter of the box's central depth (a coarse fallback).
    score: detection confidence (multiplied into the pose score). key: free-form id (e.g. scene/image/gt).
    """

    depth: np.ndarray
    camera: Camera
    model: ObjectModel
    diameter: float
    rgb: np.ndarray | None = None
    mask: np.ndarray | None = None
    box: tuple[int, int, int, int] | None = None
    score: float = 1.0
    key: object = None


@dataclass
class PoseEstimate:
    """The typed output: model -> camera pose in mm and what the pipeline saw.

    R (3,3), t (3,) mm; score in [0, 1]: the confidence of the selection criterion x the detection score (with
    ``select="depth"`` or ``"depth+appearance"`` the depth consistency of the final pose, ``check``; else the inlier ratio of the final
    pose against the flow's correspondences); ok False when no
    pose could be computed (``message`` says why; R, t are then a centroid fallback). times: seconds per stage
    (:data:`STAGES`) for this object (batched stages split evenly) and ``total``.
    T_mm (N,3) the target points (camera frame), T_hat_mm (N,3) the flow's estimate of them in the model frame.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    score: float
    ok: bool
    message: str
    inlier_ratio: float
    fitness: float
    times: dict
    T_mm: np.ndarray
    T_hat_mm: np.ndarray
    key: object = None
    check: float = float("nan")  # depth consistency of the final pose (select="depth..."), else nan
    appearance: float = float("nan")  # appearance agreement of the final pose (select="depth+appearance"), else nan

    def to_json(self) -> dict:
        return {"obj_id": int(self.obj_id), "R": np.asarray(self.R).reshape(9).tolist(),
                "t": np.asarray(self.t).reshape(3).tolist(), "score": float(self.score), "ok": bool(self.ok),
                "message": self.message, "inlier_ratio": float(self.inlier_ratio), "fitness": float(self.fitness),
                "depth_check": None if not np.isfinite(self.check) else float(self.check),
                "appearance_check": None if not np.isfinite(self.appearance) else float(self.appearance),
                "times_s": {k: float(v) for k, v in self.times.items()}, "units": "mm, model->camera, R row-major"}


@dataclass
class _ObjectState:
    qs: QuerySet
    index: ModelIndex
    fingerprint: str
    trained: bool
    scene: object = None  # ray-casting scene of the mesh, built on first use (hypothesis verification)
    axes: tuple | None = None  # (centre (3,), principal axes (3,3)) of the query points, for turned hypotheses


def mask_from_box(depth: np.ndarray, box, diameter: float) -> np.ndarray:
    """Coarse object mask from a box (x, y, w, h): box pixels with depth within diameter / 2 of the median
    depth of the box's central third."""
    H, W = depth.shape
    x, y, w, h = (int(round(v)) for v in box)
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
    m = np.zeros((H, W), dtype=bool)
    if x1 <= x0 or y1 <= y0:
        return m
    sub = depth[y0:y1, x0:x1]
    cy0, cy1 = y0 + (y1 - y0) // 3, y0 + 2 * (y1 - y0) // 3 + 1
    cx0, cx1 = x0 + (x1 - x0) // 3, x0 + 2 * (x1 - x0) // 3 + 1
    centre = depth[cy0:cy1, cx0:cx1]
    v = centre[centre > 0]
    if v.size == 0:
        return m
    med = float(np.median(v))
    m[y0:y1, x0:x1] = (sub > 0) & (np.abs(sub - med) < 0.5 * diameter)
    return m


class PoseEstimator:
    """A trained Flose model ready to estimate poses.

    checkpoint: a ``flose train`` run directory, or None for the packaged default
    (:data:`DEFAULT_CHECKPOINT`). steps: Euler steps K. solver: a :func:`flose.registration.solve_pose`
    method (``ransac+icp`` default). params: solver settings (paper defaults, mm). hypotheses: flow samples
    per object (different noise). select: how the best of several hypotheses is picked: ``"fitness"`` (ICP
    fitness, the paper's criterion), ``"depth"`` (:func:`flose.registration.verify.depth_consistency`: the
    rendered model against the observed depth, ties broken by fitness; beyond the paper) or ``"depth+appearance"``
    (the depth score plus :data:`~flose.registration.verify.APPEARANCE_WEIGHT` times
    :func:`~flose.registration.verify.appearance_agreement`, which tells apart poses that put the surface in the
    same place but the texture elsewhere; needs a checkpoint with appearance features).
    points: target and query points N per flow sample (None: the N the checkpoint was trained with). Fewer
    points make every flow step cheaper (attention ~N^2, the rest ~N); the packaged checkpoint (trained with
    N = 256) keeps its synthetic AR at 128-192 but loses the real LM-O pose for most seeds (README, "Several
    hypotheses per object").
    draws: ``"shared"`` (one subsample of T and Q per object, its conditioning shared by the H hypotheses) or
    ``"per-hypothesis"`` (each hypothesis draws its own subsample, one encoder pass per hypothesis; measured:
    no AR gain at 1.8x the cost).
    refine: how many of each object's best hypotheses (by ``select``) are refined by ICP on the dense target
    cloud (:data:`REFINE_POINTS` mask points, point-to-plane, :data:`REFINE_ICP`) and chosen from again
    (0: off, the paper). flips: with ``refine``, each refined hypothesis also enters turned by 180 degrees about
    each principal axis of the model (:func:`flose.registration.verify.turned_poses`), so 4 x ``refine``
    candidates; meant for ``select="depth"`` (fitness cannot tell a pose from its turn). Beyond the paper;
    measured in the README ("Dense refinement and turned hypotheses").
    cache_dir: where per-object query features are cached (default: ``RUN/features`` when writable, else
    ``~/.cache/flose/features``). threads: torch CPU threads (None: leave torch's setting).
    """

    def __init__(self, checkpoint: str | Path | None = None, steps: int = 10, solver: str = "ransac+icp",
                 params: SolverParams | None = None, hypotheses: int = 1, device: str = "cpu", seed: int = 0,
                 select: str = "fitness", cache_dir: str | Path | None = None, threads: int | None = None, allow_unseen: bool = False,
                 points: int | None = None, draws: str = "shared", refine: int = 0, flips: bool = True):
        if threads:
            torch.set_num_threads(int(threads))
        # the stages' libraries load here, not inside the first image's timed stages (Open3D alone ~1 s)
        import open3d  # noqa: F401
        import scipy.ndimage  # noqa: F401
        import scipy.spatial  # noqa: F401

        self.run_dir = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
        if not (self.run_dir / "config.json").is_file():
            if checkpoint is None:
                raise FloseInputError(self.run_dir, "the packaged default checkpoint is missing",
                                      "reinstall flose, or pass --checkpoint RUN_DIR of a `flose train` run")
        self.device = torch.device(device)
        self.model, self.cfg = load_checkpoint(self.run_dir, device=self.device)
        self.model.eval()
        self.steps, self.solver, self.hypotheses, self.seed = int(steps), solver, max(1, int(hypotheses)), int(seed)
        self.params = params or SolverParams()
        if select not in SELECTS:
            raise FloseInputError(None, f"unknown hypothesis selection {select!r}",
                                  "use select='fitness', 'depth' or 'depth+appearance'", field="select")
        self.select = select
        self.n_points = int(points) if points is not None else int(self.cfg.n_points)
        if not 16 <= self.n_points <= 65536:
            raise FloseInputError(None, f"points per flow sample must be in 16..65536, got {points}",
                                  f"leave it unset (the checkpoint's {self.cfg.n_points}) or pass e.g. 128", field="points")
        if draws not in ("shared", "per-hypothesis"):
            raise FloseInputError(None, f"unknown point draws {draws!r}", "use draws='shared' or 'per-hypothesis'",
                                  field="draws")
        self.draws = draws
        if int(refine) < 0:
            raise FloseInputError(None, f"refine must be >= 0, got {refine}", "pass 0 (off) or e.g. 4", field="refine")
        self.refine, self.flips = int(refine), bool(flips)
        self.allow_unseen = allow_unseen
        self.backend = None
        self.pca = None
        if self.cfg.use_appearance:
            self.backend = make_backend(self.cfg.appearance)
            self.pca = PCAProjector.load(self.run_dir / "pca.safetensors")
        elif select == "depth+appearance":
            raise FloseInputError(self.run_dir / "config.json", "select='depth+appearance' needs appearance features, "
                                  "but this checkpoint was trained without them", "use select='depth'", field="select")
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self._default_cache()
        info = {}
        p = self.run_dir / "objects.json"
        if p.is_file():
            info = json.loads(p.read_text())
        self.trained_fingerprints = {v: int(k) for k, v in info.get("fingerprints", {}).items()}
        self._objects: dict[str, _ObjectState] = {}
        self._fp_by_id: dict[int, tuple] = {}
        self._observations: dict[int, tuple] = {}
        self._checks: dict[tuple, tuple] = {}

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

    # ---- query side (once per object)
    def _fingerprint(self, model: ObjectModel) -> str:
        """mesh_fingerprint, hashed once per model object (the hot path sees the same objects every image)."""
        hit = self._fp_by_id.get(id(model))
        if hit is None or hit[0] is not model:
            hit = (model, mesh_fingerprint(model))  # keep the model alive so its id stays unique
            self._fp_by_id[id(model)] = hit
        return hit[1]

    def covers(self, model: ObjectModel) -> bool:
        """True when the checkpoint was trained on this exact mesh (always True for runs without fingerprints)."""
        return not self.trained_fingerprints or self._fingerprint(model) in self.trained_fingerprints

    def prepare_object(self, model: ObjectModel, diameter: float) -> _ObjectState:
        """Dense query sample, its appearance features (cached on disk) and the ICP index, once per mesh."""
        fp = self._fingerprint(model)
        if fp in self._objects:
            return self._objects[fp]
        trained = not self.trained_fingerprints or fp in self.trained_fingerprints
        if not trained and not self.allow_unseen:
            raise FloseInputError(model.path, f"object {model.obj_id}: this checkpoint ({self.run_dir}) was not trained on this mesh",
                                  "train one on your objects (`flose train --dataset DIR`), or pass --allow-unseen to try anyway")
        qs = QuerySet.build(model, diameter, self.cfg.query_points, seed=self.cfg.train.seed)
        if self.backend is not None:
            raw = query_features(self.backend, model, qs.points, n_views=self.cfg.appearance_views,
                                 cache_dir=self.cache_dir).features
            qs.features = self.pca.transform(raw).astype(np.float32)
        st = _ObjectState(qs, ModelIndex.of(qs.points, qs.normals), fp, trained)
        self._objects[fp] = st
        return st

    # ---- the pipeline
    def estimate(self, requests: list[PoseRequest], progress=None) -> list[PoseEstimate]:
        """Estimate every request (one batch through the networks and the solver)."""
        if not requests:
            return []
        n = len(requests)
        self._observations = {}  # id(target cloud) -> (cloud, DepthObservation), for this call's depth checks
        self._checks = {}  # (kind, id(solver result)) -> (result, check), computed once per pose in this call
        times = {k: 0.0 for k in STAGES}
        t0 = time.perf_counter()
        states = [self.prepare_object(r.model, r.diameter) for r in requests]
        prep = time.perf_counter() - t0  # query side: ~0 once cached
        samples, errors = [], {}
        ta = time.perf_counter()
        clouds = []
        for i, r in enumerate(requests):
            try:
                clouds.append(self._lift(r))
            except FloseInputError as e:
                errors[i] = e.problem
                clouds.append(None)
        times["lift"] = time.perf_counter() - ta
        ta = time.perf_counter()
        for i, (r, tc) in enumerate(zip(requests, clouds)):
            if tc is None:
                continue
            if self.backend is not None:
                if r.rgb is None:
                    raise FloseInputError(None, "this model uses appearance features but the request has no RGB image",
                                          "pass rgb, or use a checkpoint trained with --no-appearance")
                tc.features = self.pca.transform(target_features(self.backend, r.rgb, tc.mask, tc.pixels)).astype(np.float32)
        times["appearance"] = time.perf_counter() - ta
        valid = [i for i in range(n) if clouds[i] is not None]
        results: list[PoseEstimate | None] = [None] * n
        if valid:
            H = self.hypotheses
            redraw = self.draws == "per-hypothesis" and H > 1
            for i in valid:
                if redraw:  # hypothesis h of object i: its own subsample of T and Q
                    samples.extend(make_sample(states[i].qs, clouds[i], self.n_points, np.random.default_rng([self.seed, i, h]))
                                   for h in range(H))
                else:
                    samples.append(make_sample(states[i].qs, clouds[i], self.n_points, np.random.default_rng([self.seed, i])))

            batch = collate(samples, self.cfg.feat_dim, self.device)
            with torch.no_grad():
                te = time.perf_counter()
                # once per object, shared by its H flow samples (per-hypothesis draws: once per sample)
                cond = self.model.condition(batch)
                if H > 1 and not redraw:
                    cond = cond.repeat(H)
                    batch = {k: v.repeat_interleave(H, 0) if torch.is_tensor(v) else v for k, v in batch.items()}
                    samples = [s for s in samples for _ in range(H)]
                times["encoder"] = time.perf_counter() - te
                tf = time.perf_counter()
                t_hat = self.flow_samples(batch, cond, samples, [requests[i] for i in valid for _ in range(H)])
                times["flow"] = time.perf_counter() - tf
            ts = time.perf_counter()
            items, diams, T_mm = [], [], {}
            for j, i in enumerate(valid):
                for h in range(H):
                    s = samples[j * H + h]
                    if id(s) not in T_mm:  # shared draws: one T per object
                        T_mm[id(s)] = s.norm.target_to_mm(s.t)
                    items.append((T_mm[id(s)], s.norm.query_to_mm(t_hat[j * H + h]), states[i].index))
                    diams.append(requests[i].diameter)
            sols = solve_pose_batch(items, self.solver, params=self.params, diameters=diams)
            times["solver"] = time.perf_counter() - ts
            tv = time.perf_counter()
            picks = self._verify(valid, requests, clouds, states, sols, H, items)
            times["verify"] = time.perf_counter() - tv
            for j, i in enumerate(valid):
                sol, h, check = picks[j]
                R, t = sol.model_to_camera()
                conf = check if self.select != "fitness" and np.isfinite(check) else float(sol.inlier_ratio)
                look = self._look(requests[i], clouds[i], states[i], sol) if self.select == "depth+appearance" else float("nan")
                results[i] = PoseEstimate(
                    obj_id=int(requests[i].model.obj_id), R=R, t=t,
                    score=conf * float(requests[i].score) if sol.ok else 0.0,
                    ok=bool(sol.ok), message=sol.message, inlier_ratio=float(sol.inlier_ratio), fitness=float(sol.fitness),
                    times={}, T_mm=items[j * H + h][0], T_hat_mm=items[j * H + h][1], key=requests[i].key, check=check,
                    appearance=look)
        per = {k: v / max(1, len(valid)) for k, v in times.items()}
        per["lift"] = times["lift"] / n
        total = time.perf_counter() - t0
        for i in range(n):
            if results[i] is None:
                r = requests[i]
                results[i] = PoseEstimate(int(r.model.obj_id), np.eye(3), np.zeros(3), 0.0, False, errors.get(i, "no pose"),
                                          0.0, 0.0, {}, np.zeros((0, 3)), np.zeros((0, 3)), key=r.key)
            results[i].times = {**per, "query_prep": prep / n, "total": total / n}
        return results

    def _verify(self, valid, requests, clouds, states, sols, H, items) -> dict:
        """One pose per object from its H solver results ``sols[j*H:(j+1)*H]``: ``{j: (PoseResult, hypothesis
        index it came from, depth check or nan)}``. Without ``refine``: :meth:`choose_hypothesis`. With it: the
        ``refine`` best (by :meth:`hypothesis_keys`), plus their turns (``flips``), refined by one batched ICP on
        the dense target cloud of every object, then :meth:`choose_hypothesis` among the refined ones."""
        picks, groups, jobs = {}, {}, []
        for j, i in enumerate(valid):
            cand = sols[j * H:(j + 1) * H]
            r, tc, st = requests[i], clouds[i], states[i]
            if not self.refine:
                h = self.choose_hypothesis(r, tc, st, cand) if H > 1 else 0
                picks[j] = (cand[h], h, self._check(r, tc, st, cand[h]) if self.select != "fitness" else float("nan"))
                continue
            keys = self.hypothesis_keys(r, tc, st, cand)
            top = [h for h in sorted(range(H), key=lambda h: keys[h], reverse=True)[:self.refine] if cand[h].ok]
            if not top:  # nothing to refine: the solver's fallback of the first hypothesis
                picks[j] = (cand[0], 0, float("nan"))
                continue
            inside = tc.inside()
            P = tc.points[inside] if inside.sum() >= 16 else tc.points
            if len(P) > REFINE_POINTS:
                P = P[np.random.default_rng([self.seed, i]).choice(len(P), REFINE_POINTS, replace=False)]
            if self.flips and st.axes is None:
                st.axes = principal_axes(st.qs.points)
            groups[j] = []
            for h in top:
                R, t = cand[h].model_to_camera()
                for Rs, ts in [(R, t)] + (turned_poses(R, t, *st.axes) if self.flips else []):
                    groups[j].append((h, len(jobs)))
                    jobs.append(IcpJob(P, st.index, *invert(Rs, ts)))
        outs = icp_batch(jobs, self.params.replace(**REFINE_ICP)) if jobs else []
        for j, members in groups.items():
            i = valid[j]
            r, tc, st = requests[i], clouds[i], states[i]
            refined = []
            for h, k in members:
                src, o = sols[j * H + h], outs[k]
                T, T_hat = items[j * H + h][0], items[j * H + h][1]
                res = np.linalg.norm(T @ o.R.T + o.t - T_hat, axis=1) < self.params.ransac_threshold(r.diameter)
                refined.append(PoseResult(o.R, o.t, float(res.mean()), int(res.sum()), o.fitness, o.rmse,
                                          iterations={**src.iterations, "refine_icp": o.iterations},
                                          seconds=src.seconds, method=src.method + "+refine", ok=src.ok,
                                          message=src.message, inliers=res, info={**src.info, "refined_from": h}))
            b = self.choose_hypothesis(r, tc, st, refined)
            picks[j] = (refined[b], members[b][0], self._check(r, tc, st, refined[b]) if self.select != "fitness" else float("nan"))
        return picks

    def _check(self, r: PoseRequest, tc, st: _ObjectState, c) -> float:
        """Depth consistency (:func:`flose.registration.verify.depth_consistency`) of one solver result."""
        if not c.ok:
            return 0.0

        if st.scene is None:
            st.scene = ModelScene(r.model)
        obs = self._observations.get(id(tc))
        if obs is None or obs[0] is not tc:
            obs = self._observations[id(tc)] = (tc, DepthObservation.of(r.depth, tc.mask, r.camera.K))
        return self._memo("depth", c, lambda: depth_consistency(st.scene, obs[1], *c.model_to_camera(), r.diameter).score)

    def _look(self, r: PoseRequest, tc, st: _ObjectState, c) -> float:
        """Appearance agreement (:func:`flose.registration.verify.appearance_agreement`) of one solver result,
        over the observed points inside the mask."""
        if not c.ok or tc.features is None or st.qs.features is None:
            return 0.0

        sel = np.flatnonzero(tc.inside())
        if len(sel) < 16:
            sel = np.arange(len(tc.points))
        sel = sel[:: max(1, -(-len(sel) // APPEARANCE_POINTS))]  # evenly strided, at most APPEARANCE_POINTS
        return self._memo("appearance", c, lambda: appearance_agreement(
            tc.points[sel], tc.features[sel], *c.model_to_camera(), st.index.tree, st.qs.features, r.diameter).score)

    def _memo(self, kind: str, c, compute) -> float:
        """A check of one solver result, computed once per :meth:`estimate` call (ranking and reporting ask for the
        same pose's check)."""
        hit = self._checks.get((kind, id(c)))
        if hit is not None and hit[0] is c:
            return hit[1]
        value = compute()
        self._checks[(kind, id(c))] = (c, value)
        return value

    def hypothesis_keys(self, r: PoseRequest, tc, st: _ObjectState, cand: list) -> list[tuple]:
        """Sort key per hypothesis (larger = better) under ``self.select``: ``(ok, depth check, fitness)``,
        ``(ok, depth check + APPEARANCE_WEIGHT * appearance agreement, fitness)`` or ``(ok, fitness, inlier ratio)``."""
        if self.select == "depth+appearance":
            return [(c.ok, self._check(r, tc, st, c) + APPEARANCE_WEIGHT * self._look(r, tc, st, c), c.fitness) for c in cand]
        if self.select == "depth":
            return [(c.ok, self._check(r, tc, st, c), c.fitness) for c in cand]
        return [(c.ok, c.fitness, c.inlier_ratio) for c in cand]

    def choose_hypothesis(self, r: PoseRequest, tc, st: _ObjectState, cand: list) -> int:
        """Index of the pose kept among one object's hypotheses ``cand`` (PoseResult list), per ``self.select``.

        The one place a hypothesis is chosen (among the solver's results, or the refined ones with ``refine``);
        a diagnostic subclass may override it (e.g. with the ground truth, to measure the best a selector could
        do)."""
        keys = self.hypothesis_keys(r, tc, st, cand)
        return max(range(len(cand)), key=lambda h: keys[h])

    def flow_samples(self, batch: dict, cond, samples: list, requests: list) -> np.ndarray:
        """K-step Euler sampling: ``T_hat`` (B, N, 3) float32 in each sample's normalised query frame.

        The one place the flow model runs at inference; a diagnostic subclass may override it (e.g. with an
        oracle that returns the ground truth, to measure everything but the flow)."""
        g = torch.Generator(device="cpu").manual_seed(self.seed)
        return self.model.sample(batch, self.steps, generator=g, cond=cond).float().cpu().numpy()

    def _lift(self, r: PoseRequest):
        depth = np.asarray(r.depth, dtype=np.float32)
        if depth.ndim != 2:
            raise FloseInputError(None, f"depth must be (H, W), got {depth.shape}", "pass a single-channel depth map in mm")
        if r.mask is not None:
            mask = np.asarray(r.mask, dtype=bool)
        elif r.box is not None:
            mask = mask_from_box(depth, r.box, r.diameter)
        else:
            raise FloseInputError(None, "a request needs a mask or a box", "pass mask= (H,W) bool or box=(x, y, w, h)")
        tc = lift_target(depth, r.camera.K, mask, min_points=16, where=str(r.key) if r.key is not None else "")
        tc.mask = mask
        return tc


@dataclass
class StageTimes:
    """Accumulates per-stage seconds over many objects (for reports)."""

    sums: dict = field(default_factory=lambda: {k: 0.0 for k in (*STAGES, "query_prep", "total")})
    n: int = 0

    def add(self, est: PoseEstimate) -> None:
        for k in self.sums:
            self.sums[k] += float(est.times.get(k, 0.0))
        self.n += 1

    def mean(self) -> dict:
        return {k: v / max(1, self.n) for k, v in self.sums.items()}


class OracleFlowEstimator(PoseEstimator):
    """Diagnostic: the flow replaced by the ground truth ``T^r`` with a fraction of the rows moved to random
    places (outliers). Measures everything except the flow (lifting, normalisation, solver, inversion, CSV):
    the upper bound the rest of the pipeline allows. ``gt``: request key -> (R (3,3), t (3,) mm), model->camera.
    """

    def __init__(self, *args, gt: dict | None = None, outlier_fraction: float = 0.3, **kw):
        super().__init__(*args, **kw)
        self.gt = dict(gt or {})
        self.outlier_fraction = float(outlier_fraction)

    def flow_samples(self, batch, cond, samples, requests):
        rng = np.random.default_rng(self.seed)
        out = []
        for s, r in zip(samples, requests):
            R, t = self.gt[r.key]
            x = s.norm.query((s.norm.target_to_mm(s.t) - t) @ R)  # R^T (T - t), normalised query frame
            bad = rng.random(len(x)) < self.outlier_fraction
            x[bad] = rng.normal(0, 0.3, size=(int(bad.sum()), 3))
            out.append(x)
        return np.stack(out).astype(np.float32)
