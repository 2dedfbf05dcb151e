"""Open3D reference solvers (for comparison) and the classic FPFH baseline, all target -> model.

* :func:`o3d_ransac`: ``registration_ransac_based_on_correspondence`` on the pairs ``(i, i)`` of T and T_hat,
  minimal sets of 3, point-to-point estimation. ``params.confidence=None`` runs all iterations (Open3D is given
  confidence 1.0, which never stops early); a value (e.g. 0.999) is passed as Open3D's own early-stop criterion.
  Note how Open3D >= 0.13 validates a hypothesis: by *nearest neighbours* of the transformed T in the T_hat
  cloud (a KD-tree query per hypothesis, the expensive part), not by the given correspondences; those only
  drive its early-stop estimate. It returns the minimal-sample pose (no refit); we apply the same final Kabsch
  refit on the correspondence inliers as our RANSAC, so both are compared like for like (the raw pose is kept
  in ``info``).
* :func:`o3d_icp`: ``registration_icp`` (point-to-point or point-to-plane), Open3D's convergence criteria.
* :func:`fpfh_ransac_icp`: what a user without the flow model would do: voxel-downsample T and Q, PCA normals,
  FPFH features, ``registration_ransac_based_on_feature_matching`` (optionally with the mutual filter, plus
  Open3D's edge-length and distance checkers), then ICP on the full clouds.
"""

from __future__ import annotations

import time

import numpy as np

from flose.errors import import_open3d
from flose.geometry.rigid import kabsch
from flose.registration.icp import IcpJob, IcpOutput, evaluate
from flose.registration.icp import icp as icp_ours  # the name `icp` is an argument of fpfh_ransac_icp
from flose.registration.ransac import RansacOutput
from flose.registration.types import ModelIndex, PoseResult, SolverParams, _to_numpy


def _reg():
    o3d = import_open3d()

    return o3d, o3d.pipelines.registration


def _cloud(points: np.ndarray, normals: np.ndarray | None = None):
    o3d, _ = _reg()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pc


def refit_on_inliers(T: np.ndarray, T_hat: np.ndarray, R: np.ndarray, t: np.ndarray, threshold: float,
                     iterations: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kabsch refit of ``(R, t)`` on its correspondence inliers (``|R T + t - T_hat| < threshold``),
    ``iterations`` times (stops when the inlier set is stable). Returns ``(R, t, inliers (N,))``."""
    thr2 = threshold * threshold
    inl = ((T @ R.T + t - T_hat) ** 2).sum(1) < thr2
    for _ in range(max(0, int(iterations))):
        if inl.sum() < 3:
            break
        R, t = kabsch(T[inl], T_hat[inl])
        new = ((T @ R.T + t - T_hat) ** 2).sum(1) < thr2
        same = bool((new == inl).all())
        inl = new
        if same:
            break
    return R, t, inl


def o3d_ransac(T, T_hat, threshold: float, params: SolverParams = SolverParams()) -> RansacOutput:
    """Open3D's correspondence RANSAC (``ransac_iterations``, ``confidence``, ``seed`` of ``params``),
    followed by the same Kabsch refit on the inliers as our solver (``refit_iterations``).
    ``hypothesis_inliers`` is Open3D's own count (nearest-neighbour matches of the winner), ``info`` holds
    its raw pose (``raw_R``, ``raw_t``) and fitness."""
    o3d, reg = _reg()
    P, Qh = _to_numpy(T), _to_numpy(T_hat)
    n = len(P)
    if n < 3:
        return RansacOutput(np.eye(3), np.zeros(3), np.zeros(n, bool), 0, 0, 0, ok=False,
                            message=f"need >= 3 correspondences, got {n}")
    t0 = time.perf_counter()
    o3d.utility.random.seed(int(params.seed))
    corres = o3d.utility.Vector2iVector(np.stack([np.arange(n), np.arange(n)], 1).astype(np.int32))
    conf = 1.0 if params.confidence is None else float(params.confidence)
    res = reg.registration_ransac_based_on_correspondence(
        _cloud(P), _cloud(Qh), corres, float(threshold), reg.TransformationEstimationPointToPoint(False), 3, [],
        reg.RANSACConvergenceCriteria(int(params.ransac_iterations), conf))
    t_ransac = time.perf_counter() - t0
    M = np.asarray(res.transformation)
    R_raw, t_raw = M[:3, :3].copy(), M[:3, 3].copy()
    t1 = time.perf_counter()
    R, t, inl = refit_on_inliers(P, Qh, R_raw, t_raw, threshold, params.refit_iterations)
    # Open3D does not report how many samples it drew when it stops early: iterations = -1 then
    its = int(params.ransac_iterations) if params.confidence is None else -1
    out = RansacOutput(R, t, inl, int(inl.sum()), int(len(res.correspondence_set)), its,
                       seconds={"ransac": t_ransac, "refit": time.perf_counter() - t1})
    if res.fitness == 0.0 and np.allclose(M, np.eye(4)):
        out.ok, out.message = False, "Open3D RANSAC found no hypothesis"
    out.info.update(raw_R=R_raw, raw_t=t_raw, o3d_fitness=float(res.fitness))  # Open3D's pose, before the refit
    return out


def o3d_icp(T, Q, R0: np.ndarray, t0: np.ndarray, params: SolverParams = SolverParams(), *,
            max_distance: float | None = None, Q_normals: np.ndarray | None = None) -> IcpOutput:
    """Open3D ``registration_icp`` of T against Q (arguments and result as :func:`flose.registration.icp.icp`).

    Open3D stops when ``|d fitness| < icp_relative_fitness`` and ``|d rmse| < icp_relative_rmse`` (absolute
    changes), after at most ``icp_iterations``; it does not report the iteration count (``iterations`` = -1).
    """
    o3d, reg = _reg()
    model = ModelIndex.of(Q, Q_normals)
    P = _to_numpy(T)
    dmax = float(params.icp_max_distance if max_distance is None else max_distance)
    t_start = time.perf_counter()
    plane = params.icp_mode == "point_to_plane"
    est = reg.TransformationEstimationPointToPlane() if plane else reg.TransformationEstimationPointToPoint(False)
    init = np.eye(4)
    init[:3, :3], init[:3, 3] = R0, np.asarray(t0).reshape(3)
    res = reg.registration_icp(_cloud(P), model.o3d_cloud(with_normals=plane), dmax, init, est,
                               reg.ICPConvergenceCriteria(params.icp_relative_fitness, params.icp_relative_rmse,
                                                          int(params.icp_iterations)))
    M = np.asarray(res.transformation)
    return IcpOutput(M[:3, :3].copy(), M[:3, 3].copy(), float(res.fitness), float(res.inlier_rmse), -1, True,
                     time.perf_counter() - t_start)


def o3d_icp_batch(jobs: list[IcpJob], params: SolverParams = SolverParams()) -> list[IcpOutput]:
    """:func:`flose.registration.icp.icp_batch`'s problems, each solved by Open3D's ``registration_icp`` (C++; one
    call per job, same convergence rules as :func:`o3d_icp`)."""
    return [o3d_icp(j.T, j.model, j.R0, j.t0, params, max_distance=j.max_distance) for j in jobs]


def _prepare_fpfh(points: np.ndarray, normals: np.ndarray | None, voxel: float, normal_radius: float,
                  feature_radius: float, viewpoint: np.ndarray | None):
    o3d, reg = _reg()
    pc = _cloud(points, normals)
    down = pc.voxel_down_sample(voxel)
    if normals is None:
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
        if viewpoint is not None:
            down.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
        else:  # closed model: outward, away from the centroid
            p, n = np.asarray(down.points), np.asarray(down.normals).copy()
            n[((p - p.mean(0)) * n).sum(1) < 0] *= -1
            down.normals = o3d.utility.Vector3dVector(n)
    else:
        n = np.asarray(down.normals)
        down.normals = o3d.utility.Vector3dVector(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
    feat = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius, max_nn=100))
    return down, feat


def fpfh_ransac_icp(T, Q, diameter: float, *, Q_normals: np.ndarray | None = None,
                    T_normals: np.ndarray | None = None, T_viewpoint=(0.0, 0.0, 0.0), voxel_frac: float = 0.05,
                    normal_radius_factor: float = 2.0, feature_radius_factor: float = 5.0,
                    distance_factor: float = 1.5, mutual_filter: bool = False, edge_length_check: float = 0.9,
                    max_iterations: int = 100000, confidence: float = 0.999, icp: str = "o3d",
                    params: SolverParams = SolverParams(), seed: int = 0) -> PoseResult:
    """Classic feature-based registration of T (N,3) onto the model points Q (M,3) *without* correspondences.

    voxel = ``voxel_frac * diameter``; normals by PCA within ``normal_radius_factor * voxel`` (T's oriented
    towards ``T_viewpoint``, the camera centre of a depth cloud; Q's outward, or the given ``Q_normals``);
    FPFH within ``feature_radius_factor * voxel``; RANSAC on feature matches (``mutual_filter``: keep only mutual
    nearest features; Open3D falls back to all matches when fewer than 9 remain, which is common for a partial
    view against a whole model, so it is off by default) with
    Open3D's edge-length (``edge_length_check``) and distance (``distance_factor * voxel``) checkers, at most
    ``max_iterations`` hypotheses with early stop at ``confidence``; then ICP of the full T against Q
    (``icp="o3d"``: Open3D, ``"ours"``: :func:`flose.registration.icp.icp`, ``"none"``) with ``params``.
    Lengths in the units of the points (mm or normalised; ``diameter`` in the same unit).
    Returns a :class:`PoseResult` (target -> model); inlier fields count the final ICP matches.
    """
    o3d, reg = _reg()
    t_start = time.perf_counter()
    P = _to_numpy(T)
    model = ModelIndex.of(Q, Q_normals)
    dmax = params.icp_threshold(diameter)
    if len(P) < 3 or len(model) < 3:
        return PoseResult(np.eye(3), np.zeros(3), 0.0, 0, 0.0, 0.0, method="fpfh", ok=False,
                          message=f"need >= 3 points (T {len(P)}, Q {len(model)})")
    voxel = float(voxel_frac) * float(diameter)
    o3d.utility.random.seed(int(seed))
    src, fs = _prepare_fpfh(P, None if T_normals is None else _to_numpy(T_normals), voxel,
                            normal_radius_factor * voxel, feature_radius_factor * voxel,
                            None if T_viewpoint is None else np.asarray(T_viewpoint, dtype=np.float64))
    dst, fd = _prepare_fpfh(model.points, model._normals, voxel, normal_radius_factor * voxel,
                            feature_radius_factor * voxel, None)
    t_feat = time.perf_counter() - t_start
    t1 = time.perf_counter()
    dist = distance_factor * voxel
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(edge_length_check),
                reg.CorrespondenceCheckerBasedOnDistance(dist)]
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # no "fall back" warnings
        res = reg.registration_ransac_based_on_feature_matching(
            src, dst, fs, fd, bool(mutual_filter), dist, reg.TransformationEstimationPointToPoint(False), 3,
            checkers, reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    M = np.asarray(res.transformation)
    R, t = M[:3, :3].copy(), M[:3, 3].copy()
    t_ransac = time.perf_counter() - t1
    t2 = time.perf_counter()
    its = {"ransac": int(max_iterations)}
    if icp == "o3d":
        out = o3d_icp(P, model, R, t, params, max_distance=dmax)
        R, t = out.R, out.t
    elif icp == "ours":
        out = icp_ours(P, model, R, t, params, max_distance=dmax)
        R, t = out.R, out.t
        its["icp"] = out.iterations
    elif icp != "none":
        raise ValueError(f"icp must be 'o3d', 'ours' or 'none', got {icp!r}")
    t_icp = time.perf_counter() - t2
    fit, rmse, d, _ = evaluate(P, model, R, t, dmax, params.icp_workers)
    ok = bool(res.fitness > 0)
    return PoseResult(R, t, inlier_ratio=fit, n_inliers=int(np.isfinite(d).sum()), fitness=fit, rmse=rmse,
                      iterations=its, seconds={"features": t_feat, "ransac": t_ransac, "icp": t_icp,
                                               "total": time.perf_counter() - t_start},
                      method="fpfh" + ("" if icp == "none" else f"+{icp}-icp"), ok=ok,
                      message="" if ok else "FPFH RANSAC found no hypothesis",
                      info={"voxel": voxel, "n_source": len(src.points), "n_target": len(dst.points),
                            "ransac_fitness": float(res.fitness), "ransac_rmse": float(res.inlier_rmse),
                            "n_feature_matches": int(len(res.correspondence_set))})
