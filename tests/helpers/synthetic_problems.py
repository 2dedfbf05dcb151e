"""Synthetic solver problems (tests and ``benchmarks/bench_registration.py``): a partial view of a mesh and
flow-like correspondences with a chosen outlier fraction and noise. Lengths in mm.

A problem holds the observed points ``T`` (camera frame, the visible part of the surface seen from the
origin), their correspondences ``T_hat`` in the model frame (the true positions plus noise; a fraction of them
replaced by outliers), the model points ``Q`` with normals, and the ground truth target -> model map
``(R_gt, t_gt)`` (``T_hat ~ R_gt T + t_gt`` for the inliers).

Outlier models: ``"surface"`` (a random point of the whole model surface: a wrong correspondence that still
lies on the object, like a flow-model error), ``"box"`` (uniform in the model's bounding box grown by 20 %),
``"fig5"`` (every point gets an error whose magnitude follows the paper's Fig. 5 inlier-ratio curve:
18/38/65/75/82/88 % within 0.5/1/2/3/5/10 % of the diameter, the remaining 12 % are surface outliers;
``outlier_frac`` is then ignored).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flose.geometry.mesh import compute_model_info
from flose.types import ObjectModel, Symmetries
from flose.geometry.pointcloud import sample_surface
from flose.geometry.rigid import invert, random_rotation, rotation_angle_deg

#: the paper's Fig. 5: fraction of T_hat within tau (fraction of the diameter) of T^r
FIG5_TAU = np.array([0.0, 0.005, 0.01, 0.02, 0.03, 0.05, 0.10])
FIG5_RATIO = np.array([0.0, 0.18, 0.38, 0.65, 0.75, 0.82, 0.88])


@dataclass
class SyntheticProblem:
    T: np.ndarray
    T_hat: np.ndarray
    Q: np.ndarray
    Q_normals: np.ndarray
    R_gt: np.ndarray  # target -> model
    t_gt: np.ndarray
    is_inlier: np.ndarray  # (N,) bool: T_hat[i] is a (noisy) true correspondence
    diameter: float
    R_cam: np.ndarray  # model -> camera (the project's pose convention)
    t_cam: np.ndarray


def visible_points(points: np.ndarray, normals: np.ndarray, cam: np.ndarray, diameter: float) -> np.ndarray:
    """Indices of surface points visible from ``cam`` (model frame): facing it and kept by Open3D's
    hidden point removal."""
    import open3d as o3d

    facing = np.nonzero(((cam[None] - points) * normals).sum(1) > 0)[0]
    if len(facing) < 4:
        return facing
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[facing]))
    radius = np.linalg.norm(cam - points.mean(0)) * 100.0
    _, keep = pc.hidden_point_removal(cam, radius)
    return facing[np.asarray(keep, dtype=np.int64)]


def make_problem(model: ObjectModel, rng: np.random.Generator, n: int = 1024, outlier_frac: float = 0.5,
                 noise_mm: float = 1.0, sensor_noise_mm: float = 0.5, outliers: str = "surface",
                 n_model: int = 8192, n_dense: int = 20000, distance_mm: tuple = (600.0, 900.0),
                 partial: bool = True) -> SyntheticProblem:
    """A random pose of ``model`` seen from the camera origin; ``n`` correspondences (see module doc)."""
    diameter = compute_model_info(model, Symmetries()).diameter
    dense, dense_n, _ = sample_surface(model, n_dense, rng)
    Q, Qn, _ = sample_surface(model, n_model, rng)
    R_cam = random_rotation(rng)
    t_cam = np.array([rng.uniform(-100, 100), rng.uniform(-80, 80), rng.uniform(*distance_mm)])
    R_gt, t_gt = invert(R_cam, t_cam)  # camera -> model
    if partial:
        cam_model = t_gt  # the camera centre (origin) in the model frame
        vis = visible_points(dense, dense_n, cam_model, diameter)
        if len(vis) < 3:
            vis = np.arange(len(dense))
    else:
        vis = np.arange(len(dense))
    sel = rng.choice(vis, size=n, replace=len(vis) < n)
    p_model = dense[sel]
    T = p_model @ R_cam.T + t_cam + rng.normal(0.0, sensor_noise_mm, size=(n, 3))
    if outliers == "fig5":
        u = rng.random(n)
        inl = u < FIG5_RATIO[-1]
        tau = np.interp(u[inl], FIG5_RATIO, FIG5_TAU)
        d = rng.normal(size=(int(inl.sum()), 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        T_hat = p_model.copy()
        T_hat[inl] += d * (tau * diameter)[:, None]
        T_hat[~inl] = dense[rng.integers(len(dense), size=int((~inl).sum()))]
    else:
        T_hat = p_model + rng.normal(0.0, noise_mm, size=(n, 3))
        n_out = int(round(outlier_frac * n))
        out = rng.choice(n, size=n_out, replace=False)
        inl = np.ones(n, dtype=bool)
        inl[out] = False
        if outliers == "surface":
            T_hat[out] = dense[rng.integers(len(dense), size=n_out)]
        elif outliers == "box":
            lo, hi = model.vertices.min(0), model.vertices.max(0)
            c, h = (lo + hi) / 2, (hi - lo) / 2 * 1.2
            T_hat[out] = c + rng.uniform(-1, 1, size=(n_out, 3)) * h
        else:
            raise ValueError(f"outliers must be 'surface', 'box' or 'fig5', got {outliers!r}")
    return SyntheticProblem(T=T, T_hat=T_hat, Q=Q, Q_normals=Qn, R_gt=R_gt, t_gt=t_gt, is_inlier=inl,
                            diameter=diameter, R_cam=R_cam, t_cam=t_cam)


def pose_errors(R: np.ndarray, t: np.ndarray, prob: SyntheticProblem) -> tuple[float, float]:
    """(rotation error deg, translation error mm) of a target -> model estimate, measured on the model ->
    camera pose (the translation error is that of the object's origin in the camera frame)."""

    Rc, tc = invert(R, t)
    return rotation_angle_deg(Rc, prob.R_cam), float(np.linalg.norm(tc - prob.t_cam))
