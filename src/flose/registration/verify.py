"""Hypothesis verification against the observed depth (beyond the paper: it keeps the single most-inlier pose).

When several pose hypotheses exist for one object (several flow samples, ``PoseEstimator(hypotheses=H)``), the
paper's criterion (ICP fitness: the fraction of target points within 1 cm of the model) cannot tell a pose
from its flip: a wrong pose whose back side is fitted to the visible surface scores as high as the right one.
The depth image can: render the model at the hypothesis and compare with what the sensor saw.

For a hypothesis (R, t) (model -> camera, mm), on a pixel grid over the union of the object's mask box and the
hypothesis' projected box (strided so that at most ``max_rays`` rays are cast):

* ``explained``: among the mask pixels with valid depth, the fraction where the rendered model surface lies
  within ``tau`` of the observed depth (the hypothesis explains the observation);
* ``violation``: among the pixels the model covers where depth is valid, the fraction where the rendered
  surface is more than ``tau`` *in front of* the observed surface (the model would occupy space the sensor
  saw through: impossible; a surface behind the observed one is merely occluded, and allowed);
* ``score = explained * (1 - violation)`` in [0, 1].

``tau = tau_frac * diameter`` (default 5 %). Units: mm; depth 0 = missing. Pixel convention: OpenCV (integer
coordinates are pixel centres), as :func:`flose.geometry.camera.pixel_rays`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flose.geometry.camera import pixel_rays


@dataclass(frozen=True)
class DepthCheck:
    """Result of :func:`depth_consistency` (fractions in [0, 1]; ``rays`` = pixels compared)."""

    score: float
    explained: float
    violation: float
    rays: int


def _box_union(mask: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, bbox_model: np.ndarray,
               shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    H, W = shape
    v, u = np.nonzero(mask)
    x0, x1, y0, y1 = u.min(), u.max() + 1, v.min(), v.max() + 1
    corners = np.array([[a, b, c] for a in bbox_model[:, 0] for b in bbox_model[:, 1] for c in bbox_model[:, 2]])
    pc = corners @ R.T + t
    if np.all(pc[:, 2] > 1e-6):
        px = pc @ K.T
        uu, vv = px[:, 0] / px[:, 2], px[:, 1] / px[:, 2]
        x0, x1 = min(x0, int(np.floor(uu.min()))), max(x1, int(np.ceil(uu.max())) + 1)
        y0, y1 = min(y0, int(np.floor(vv.min()))), max(y1, int(np.ceil(vv.max())) + 1)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def depth_consistency(scene, K: np.ndarray, depth: np.ndarray, mask: np.ndarray, R: np.ndarray, t: np.ndarray,
                      diameter: float, tau_frac: float = 0.05, max_rays: int = 4096) -> DepthCheck:
    """Score one hypothesis against the observed depth (see the module docstring).

    scene: a ray-casting scene of the model in its frame (:class:`flose.geometry.render.ModelScene`, mm).
    K (3, 3) px; depth (H, W) mm, 0 = missing; mask (H, W) bool; R (3, 3), t (3,) mm model -> camera.
    """
    mask = np.asarray(mask, dtype=bool)
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if not mask.any() or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        return DepthCheck(0.0, 0.0, 1.0, 0)
    verts = scene.model.vertices
    bbox = np.stack([verts.min(0), verts.max(0)], 0)
    win = _box_union(mask, K, R, t, bbox, depth.shape)
    if win is None:
        return DepthCheck(0.0, 0.0, 1.0, 0)
    x0, y0, x1, y1 = win
    stride = max(1, int(np.ceil(np.sqrt((x1 - x0) * (y1 - y0) / max_rays))))
    ys, xs = np.mgrid[y0:y1:stride, x0:x1:stride]
    xs, ys = xs.ravel(), ys.ravel()
    d_cam = pixel_rays(K, xs, ys).astype(np.float32)
    o_m = (-R.T @ t).astype(np.float32)
    d_m = d_cam @ R.astype(np.float32)
    t_hit, _, _, _, hit = scene.cast(np.broadcast_to(o_m, d_m.shape), d_m)
    d_r = np.where(hit, t_hit, 0.0)  # z-depth: the ray directions have z = 1 in the camera frame
    d_o = depth[ys, xs]
    m = mask[ys, xs]
    tau = tau_frac * float(diameter)
    valid = d_o > 0
    obs = m & valid
    n_obs = int(obs.sum())
    explained = float((obs & hit & (np.abs(d_r - d_o) < tau)).sum()) / max(1, n_obs)
    cov = hit & valid
    violation = float((cov & (d_r < d_o - tau)).sum()) / max(1, int(cov.sum()))
    if n_obs == 0:
        return DepthCheck(0.0, 0.0, violation, len(xs))
    return DepthCheck(explained * (1.0 - violation), explained, violation, len(xs))
