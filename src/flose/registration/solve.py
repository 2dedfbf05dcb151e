"""One interface for every pose solver, behind two registries (the paper, Sec. 3, the last step).

A method name is ``"<initialiser>"`` or ``"<initialiser>+<refiner>"``:

=============== ==================================================================================
initialisers    ``svd`` (one Kabsch on all correspondences), ``ransac`` (ours, batched torch),
                ``o3d-ransac`` (Open3D's correspondence RANSAC + the same refit), ``fpfh`` (Open3D FPFH
                feature matching + RANSAC; ignores ``T_hat``, needs ``diameter``)
refiners        ``icp`` (ours, vectorised, cKDTree), ``o3d-icp`` (Open3D ``registration_icp``)
=============== ==================================================================================

so ``svd``, ``svd+icp``, ``ransac``, ``ransac+icp`` (the default, the paper's solver), ``o3d-ransac+o3d-icp``,
``fpfh+icp``, ... New stages are added with :func:`register_initialiser` / :func:`register_refiner`.

Every solver returns the **target -> model** map (``T_hat ~ R T + t``) in the units of its inputs; see
:mod:`flose.registration.types` for units (mm or normalised) and :meth:`PoseResult.model_to_camera`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from flose.geometry.rigid import kabsch
from flose.registration.icp import IcpJob, IcpOutput, evaluate, icp_batch
from flose.registration.baselines import fpfh_ransac_icp, o3d_icp, o3d_ransac
from flose.registration.ransac import RansacOutput, ransac_batch
from flose.registration.types import ModelIndex, PoseResult, SolverParams, _to_numpy

DEFAULT_METHOD = "ransac+icp"


@dataclass
class Problem:
    """One object's inputs as the stages see them. ``T``/``T_hat`` as given (numpy or torch: the RANSAC keeps
    torch tensors on their device), ``P``/``P_hat`` float64 numpy copies; ``model``: the model points."""

    T: object
    T_hat: object
    P: np.ndarray
    P_hat: np.ndarray | None
    model: ModelIndex
    params: SolverParams
    diameter: float | None = None

    @property
    def inlier_threshold(self) -> float:
        return self.params.ransac_threshold(self.diameter)

    @property
    def icp_threshold(self) -> float:
        return self.params.icp_threshold(self.diameter)


@dataclass
class Stage:
    """What a stage returns: a pose (target -> model), a failure flag, and its bookkeeping.
    ``fitness``/``rmse`` are filled by stages that measured them against Q at this pose (ICP)."""

    R: np.ndarray
    t: np.ndarray
    ok: bool = True
    message: str = ""
    iterations: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)
    fitness: float | None = None
    rmse: float | None = None


Initialiser = Callable[[Problem], Stage]
BatchInitialiser = Callable[[Sequence[Problem]], list]
Refiner = Callable[[Problem, np.ndarray, np.ndarray], Stage]
BatchRefiner = Callable[[Sequence[Problem], Sequence[Stage]], list]

_INITIALISERS: dict[str, Initialiser] = {}
_BATCH_INITIALISERS: dict[str, BatchInitialiser] = {}
_REFINERS: dict[str, Refiner] = {}
_BATCH_REFINERS: dict[str, BatchRefiner] = {}
_NEEDS_CORRESPONDENCES: dict[str, bool] = {}


def register_initialiser(name: str, *, batched: BatchInitialiser | None = None, correspondences: bool = True):
    """Decorator: register ``fn(problem) -> Stage`` as the initial pose estimator ``name``.
    ``batched``: optional ``fn(problems) -> list[Stage]`` used by :func:`solve_pose_batch`;
    ``correspondences=False`` for estimators that do not use ``T_hat``."""

    def deco(fn: Initialiser) -> Initialiser:
        _INITIALISERS[name] = fn
        _NEEDS_CORRESPONDENCES[name] = correspondences
        if batched is not None:
            _BATCH_INITIALISERS[name] = batched
        return fn

    return deco


def register_refiner(name: str, *, batched: BatchRefiner | None = None):
    """Decorator: register ``fn(problem, R, t) -> Stage`` as the pose refiner ``name``.
    ``batched``: optional ``fn(problems, initial_stages) -> list[Stage]`` used by :func:`solve_pose_batch`."""

    def deco(fn: Refiner) -> Refiner:
        _REFINERS[name] = fn
        if batched is not None:
            _BATCH_REFINERS[name] = batched
        return fn

    return deco


def available_methods() -> list[str]:
    """Every valid method name (initialisers alone and every initialiser+refiner pair)."""
    return sorted(_INITIALISERS) + sorted(f"{a}+{b}" for a in _INITIALISERS for b in _REFINERS)


def _parse(method: str) -> tuple[str, str | None]:
    init, _, ref = method.partition("+")
    if init not in _INITIALISERS or (ref and ref not in _REFINERS):
        raise ValueError(f"unknown pose solver {method!r}; initialisers {sorted(_INITIALISERS)}, refiners "
                         f"{sorted(_REFINERS)} (e.g. {DEFAULT_METHOD!r})")
    return init, ref or None


# ------------------------------------------------------------------------------------------------
# initialisers
# ------------------------------------------------------------------------------------------------


@register_initialiser("svd")
def _init_svd(pb: Problem) -> Stage:
    """Kabsch on all correspondences (no outlier rejection)."""
    t0 = time.perf_counter()
    P, Ph = pb.P, pb.P_hat
    reason = _degenerate(pb)
    if reason:
        return _fail_stage(pb, reason)
    R, t = kabsch(P, Ph)
    return Stage(R, t, seconds={"svd": time.perf_counter() - t0}, iterations={"svd": 1})


def _stage_from_ransac(o: RansacOutput) -> Stage:
    return Stage(o.R, o.t, ok=o.ok, message=o.message, iterations={"ransac": o.iterations},
                 seconds=dict(o.seconds),
                 info={"ransac_inliers": o.hypothesis_inliers, "ransac_scored": o.scored,
                       "refit_inliers": o.n_inliers, **o.info})


def _init_ransac_batch(pbs: Sequence[Problem]) -> list[Stage]:
    if not pbs:
        return []
    params = pbs[0].params
    outs = ransac_batch([(pb.T, pb.T_hat) for pb in pbs], [pb.inlier_threshold for pb in pbs], params)
    return [_stage_from_ransac(o) for o in outs]


@register_initialiser("ransac", batched=_init_ransac_batch)
def _init_ransac(pb: Problem) -> Stage:
    """Our batched correspondence RANSAC (:mod:`flose.registration.ransac`)."""
    return _init_ransac_batch([pb])[0]


@register_initialiser("o3d-ransac")
def _init_o3d_ransac(pb: Problem) -> Stage:
    """Open3D's correspondence RANSAC, then the same Kabsch refit (:func:`flose.registration.baselines.o3d_ransac`)."""
    return _stage_from_ransac(o3d_ransac(pb.P, pb.P_hat, pb.inlier_threshold, pb.params))


@register_initialiser("fpfh", correspondences=False)
def _init_fpfh(pb: Problem) -> Stage:
    """FPFH feature matching + RANSAC (Open3D), no correspondences needed (needs ``diameter``)."""
    if pb.diameter is None:
        raise ValueError("method 'fpfh' needs diameter= (voxel and feature radii are fractions of it)")
    r = fpfh_ransac_icp(pb.P, pb.model, pb.diameter, icp="none", params=pb.params, seed=pb.params.seed)
    return Stage(r.R, r.t, ok=r.ok, message=r.message, iterations={"fpfh_ransac": r.iterations["ransac"]},
                 seconds={"fpfh_features": r.seconds["features"], "fpfh_ransac": r.seconds["ransac"]}, info=r.info)


# ------------------------------------------------------------------------------------------------
# refiners
# ------------------------------------------------------------------------------------------------


def _stage_from_icp(pb: Problem, o: IcpOutput) -> Stage:
    return Stage(o.R, o.t, ok=True, message=o.message, iterations={"icp": o.iterations}, seconds={"icp": o.seconds},
                 info={"icp_converged": o.converged, "icp_mode": pb.params.icp_mode}, fitness=o.fitness, rmse=o.rmse)


def _ref_icp_batch(pbs: Sequence[Problem], inits: Sequence[Stage]) -> list[Stage]:
    """All problems in one :func:`flose.registration.icp.icp_batch` call per parameter set."""
    out: list[Stage | None] = [None] * len(pbs)
    by_params: dict[SolverParams, list[int]] = {}
    for k, pb in enumerate(pbs):
        by_params.setdefault(pb.params, []).append(k)
    for params, ks in by_params.items():
        jobs = [IcpJob(pbs[k].P, pbs[k].model, inits[k].R, inits[k].t, pbs[k].icp_threshold) for k in ks]
        for k, o in zip(ks, icp_batch(jobs, params)):
            out[k] = _stage_from_icp(pbs[k], o)
    return out


@register_refiner("icp", batched=_ref_icp_batch)
def _ref_icp(pb: Problem, R: np.ndarray, t: np.ndarray) -> Stage:
    """Our vectorised ICP (:func:`flose.registration.icp.icp`)."""
    return _ref_icp_batch([pb], [Stage(R, t)])[0]


@register_refiner("o3d-icp")
def _ref_o3d_icp(pb: Problem, R: np.ndarray, t: np.ndarray) -> Stage:
    o = o3d_icp(pb.P, pb.model, R, t, pb.params, max_distance=pb.icp_threshold)
    return Stage(o.R, o.t, iterations={"icp": o.iterations}, seconds={"icp": o.seconds},
                 info={"icp_mode": pb.params.icp_mode}, fitness=o.fitness, rmse=o.rmse)


# ------------------------------------------------------------------------------------------------
# public entry points
# ------------------------------------------------------------------------------------------------


def _degenerate(pb: Problem) -> str:
    """Why the correspondences cannot define a pose ('' if they can): fewer than 3, or T / T_hat coincident or
    collinear (rank < 2 after centring). Checked before every correspondence-based initialiser."""
    if len(pb.P) < 3:
        return f"need >= 3 correspondences, got {len(pb.P)}"
    for name, X in (("T", pb.P), ("T_hat", pb.P_hat)):
        s = np.linalg.svd(X - X.mean(0), compute_uv=False)
        if not s[0] > 0 or s[1] <= 1e-9 * s[0]:
            return f"degenerate correspondences: the points of {name} are coincident or collinear"
    return ""


def _fail_stage(pb: Problem, message: str) -> Stage:
    n = len(pb.P)
    t = (pb.P_hat.mean(0) - pb.P.mean(0)) if (n and pb.P_hat is not None and len(pb.P_hat)) else np.zeros(3)
    return Stage(np.eye(3), np.asarray(t, dtype=np.float64), ok=False, message=message)


def _problem(T, T_hat, Q, Q_normals, params: SolverParams, diameter, needs_corr: bool) -> Problem:
    P = _to_numpy(T)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"T must be (N, 3), got {P.shape}")
    if T_hat is None:
        if needs_corr:
            raise ValueError("this solver needs the correspondences T_hat (N, 3)")
        Ph = None
    else:
        Ph = _to_numpy(T_hat)
        if Ph.shape != P.shape:
            raise ValueError(f"T_hat {Ph.shape} must have the shape of T {P.shape}")
    if not np.isfinite(P).all() or (Ph is not None and not np.isfinite(Ph).all()):
        raise ValueError("T / T_hat contain NaN or inf")
    model = ModelIndex.of(Q, Q_normals)
    return Problem(T, T_hat, P, Ph, model, params, None if diameter is None else float(diameter))


def _finish(pb: Problem, method: str, init: Stage, ref: Stage | None, t_start: float,
            shared_seconds: float = 0.0) -> PoseResult:
    st = ref if ref is not None else init
    R, t = np.asarray(st.R, dtype=np.float64), np.asarray(st.t, dtype=np.float64).reshape(3)
    t_eval = time.perf_counter()
    inliers, n_in, ratio = None, 0, 0.0
    if pb.P_hat is not None and len(pb.P):
        thr = pb.inlier_threshold
        inliers = ((pb.P @ R.T + t - pb.P_hat) ** 2).sum(1) < thr * thr
        n_in, ratio = int(inliers.sum()), float(inliers.mean())
    if st.fitness is not None:
        fit, rmse = st.fitness, st.rmse
    elif len(pb.P) and len(pb.model):
        fit, rmse, _, _ = evaluate(pb.P, pb.model, R, t, pb.icp_threshold, pb.params.icp_workers)
    else:
        fit, rmse = 0.0, 0.0
    seconds = {**init.seconds, **(ref.seconds if ref else {}), "evaluate": time.perf_counter() - t_eval}
    seconds["total"] = time.perf_counter() - t_start + shared_seconds
    msg = "; ".join(m for m in (init.message, ref.message if ref else "") if m)
    return PoseResult(R=R, t=t, inlier_ratio=ratio, n_inliers=n_in, fitness=float(fit), rmse=float(rmse),
                      iterations={**init.iterations, **(ref.iterations if ref else {})}, seconds=seconds,
                      method=method, ok=bool(init.ok), message=msg, inliers=inliers,
                      info={**init.info, **(ref.info if ref else {})})


def solve_pose(T, T_hat, Q, method: str = DEFAULT_METHOD, *, Q_normals: np.ndarray | None = None,
               params: SolverParams = SolverParams(), diameter: float | None = None) -> PoseResult:
    """Rigid pose target -> model from correspondences ``T[i] <-> T_hat[i]``, refined against the model.

    T: (N,3) observed points (camera frame); T_hat: (N,3) their estimate in the model frame (the flow output),
    or None for methods that need no correspondences (``fpfh``); Q: (M,3) model points (model frame) or a
    :class:`ModelIndex` (cache it per object: KD-tree, normals); Q_normals: (M,3) for point-to-plane ICP
    (estimated when missing). numpy arrays or torch tensors (any device: our RANSAC runs there).
    method: ``"ransac+icp"`` (default), ``"ransac"``, ``"svd"``, ``"svd+icp"``, ``"o3d-ransac+o3d-icp"``,
    ``"fpfh+icp"``, ... (:func:`available_methods`). params: :class:`SolverParams` (paper defaults, mm);
    diameter: the object diameter in the units of the points, needed by ``*_frac`` thresholds and ``fpfh``.

    Returns a :class:`PoseResult` (``T_hat ~ R T + t``; ``ok=False`` with a message when no pose could be found,
    e.g. fewer than 3 points or only degenerate samples). Raises ValueError for malformed inputs (shapes,
    NaN/inf, unknown method).
    """
    t_start = time.perf_counter()
    init_name, ref_name = _parse(method)
    pb = _problem(T, T_hat, Q, Q_normals, params, diameter, _NEEDS_CORRESPONDENCES[init_name])
    reason = _degenerate(pb) if _NEEDS_CORRESPONDENCES[init_name] else ""
    init = _fail_stage(pb, reason) if reason else _INITIALISERS[init_name](pb)
    ref = _REFINERS[ref_name](pb, init.R, init.t) if (ref_name and init.ok) else None
    return _finish(pb, method, init, ref, t_start)


def solve_pose_batch(items: Sequence, method: str = DEFAULT_METHOD, *, params: SolverParams = SolverParams(),
                     diameters: Sequence[float | None] | None = None) -> list[PoseResult]:
    """Several objects (e.g. all detections of one image) at once.

    items: sequence of ``(T, T_hat, Q)`` or ``(T, T_hat, Q, Q_normals)`` with different N per object
    (Q may be a :class:`ModelIndex`). The initialiser and the refiner run batched when they support it
    (``ransac``: one padded batch, each object getting exactly the result it would get alone; ``icp``: one
    :func:`flose.registration.icp.icp_batch`, each problem following its own ICP rules; pass the same
    ModelIndex for problems of the same object so that they share KD-tree queries).
    ``seconds`` of a batched stage are the batch time divided by the number of objects.
    """
    t_start = time.perf_counter()
    init_name, ref_name = _parse(method)
    items = list(items)
    diam = [None] * len(items) if diameters is None else list(diameters)
    if len(diam) != len(items):
        raise ValueError(f"{len(diam)} diameters for {len(items)} objects")
    pbs = []
    for it, d in zip(items, diam):
        if len(it) not in (3, 4):
            raise ValueError("each item must be (T, T_hat, Q) or (T, T_hat, Q, Q_normals)")
        T, T_hat, Q = it[:3]
        pbs.append(_problem(T, T_hat, Q, it[3] if len(it) == 4 else None, params, d,
                            _NEEDS_CORRESPONDENCES[init_name]))
    t_prep = time.perf_counter() - t_start
    t_init = time.perf_counter()
    reasons = [_degenerate(pb) if _NEEDS_CORRESPONDENCES[init_name] else "" for pb in pbs]
    good = [pb for pb, why in zip(pbs, reasons) if not why]
    if init_name in _BATCH_INITIALISERS:
        solved = iter(_BATCH_INITIALISERS[init_name](good))
    else:
        solved = iter([_INITIALISERS[init_name](pb) for pb in good])
    inits = [_fail_stage(pb, why) if why else next(solved) for pb, why in zip(pbs, reasons)]
    shared = (t_prep + time.perf_counter() - t_init) / max(1, len(pbs))
    refs: list[Stage | None] = [None] * len(pbs)
    todo = [k for k, init in enumerate(inits) if init.ok] if ref_name else []
    if todo:
        t_ref = time.perf_counter()
        if ref_name in _BATCH_REFINERS:
            stages = _BATCH_REFINERS[ref_name]([pbs[k] for k in todo], [inits[k] for k in todo])
        else:
            stages = [_REFINERS[ref_name](pbs[k], inits[k].R, inits[k].t) for k in todo]
        for k, st in zip(todo, stages):
            refs[k] = st
        shared += (time.perf_counter() - t_ref) / len(pbs)
    out = []
    for pb, init, ref in zip(pbs, inits, refs):
        res = _finish(pb, method, init, ref, time.perf_counter(), shared)
        res.info["batch_size"] = len(pbs)
        out.append(res)
    return out
