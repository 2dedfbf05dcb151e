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

Depth cannot tell two poses apart that put the model's surface in the same place (a near-symmetric shape turned
over): both explain the observed depth equally well. The appearance can: :func:`appearance_agreement` compares the
frozen appearance features of the observed points with those of the model points the pose puts them on (mean
cosine). ``PoseEstimator(select="depth+appearance")`` ranks by ``depth score + APPEARANCE_WEIGHT * agreement``.
A measured example (the real TYO-L basket): docs/results.md#appearance-check.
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


@dataclass(frozen=True)
class DepthObservation:
    """What the hypotheses of one object are checked against; build it once per object with :meth:`of`.

    depth (H, W) float32 mm (0 = missing); mask (H, W) bool; K (3, 3) px; box: the mask's bounding box
    ``(x0, y0, x1, y1)`` (exclusive ends), None for an empty mask.
    """

    depth: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    box: tuple[int, int, int, int] | None

    @staticmethod
    def of(depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> "DepthObservation":
        depth = np.asarray(depth, dtype=np.float32)
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth.shape:
            raise ValueError(f"mask {mask.shape} and depth {depth.shape} differ in shape")
        v, u = np.nonzero(mask)
        box = (int(u.min()), int(v.min()), int(u.max()) + 1, int(v.max()) + 1) if len(u) else None
        return DepthObservation(depth, mask, np.asarray(K, dtype=np.float64), box)


def _window(obs: DepthObservation, R: np.ndarray, t: np.ndarray, bounds: np.ndarray) -> tuple[int, int, int, int] | None:
    """Union of the mask box and the projected model box at (R, t), clipped to the image."""
    H, W = obs.depth.shape
    x0, y0, x1, y1 = obs.box
    corners = np.array([[a, b, c] for a in bounds[:, 0] for b in bounds[:, 1] for c in bounds[:, 2]])
    pc = corners @ R.T + t
    if np.all(pc[:, 2] > 1e-6):
        px = pc @ obs.K.T
        uu, vv = px[:, 0] / px[:, 2], px[:, 1] / px[:, 2]
        x0, x1 = min(x0, int(np.floor(uu.min()))), max(x1, int(np.ceil(uu.max())) + 1)
        y0, y1 = min(y0, int(np.floor(vv.min()))), max(y1, int(np.ceil(vv.max())) + 1)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def depth_consistency(scene, obs: DepthObservation, R: np.ndarray, t: np.ndarray, diameter: float,
                      tau_frac: float = 0.05, max_rays: int = 4096) -> DepthCheck:
    """Score one hypothesis against the observed depth (see the module docstring).

    scene: a ray-casting scene of the model in its frame (:class:`flose.geometry.render.ModelScene`, mm).
    obs: the object's observation (:meth:`DepthObservation.of`); R (3, 3), t (3,) mm model -> camera.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if obs.box is None or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        return DepthCheck(0.0, 0.0, 1.0, 0)
    win = _window(obs, R, t, scene.bounds)
    if win is None:
        return DepthCheck(0.0, 0.0, 1.0, 0)
    x0, y0, x1, y1 = win
    stride = max(1, int(np.ceil(np.sqrt((x1 - x0) * (y1 - y0) / max_rays))))
    ys, xs = np.mgrid[y0:y1:stride, x0:x1:stride]
    xs, ys = xs.ravel(), ys.ravel()
    d_cam = pixel_rays(obs.K, xs, ys).astype(np.float32)
    o_m = (-R.T @ t).astype(np.float32)
    d_m = d_cam @ R.astype(np.float32)
    t_hit, _, _, _, hit = scene.cast(np.broadcast_to(o_m, d_m.shape), d_m)
    d_r = np.where(hit, t_hit, 0.0)  # z-depth: the ray directions have z = 1 in the camera frame
    d_o = obs.depth[ys, xs]
    m = obs.mask[ys, xs]
    tau = tau_frac * float(diameter)
    valid = d_o > 0
    seen = m & valid
    n_seen = int(seen.sum())
    cov = hit & valid
    violation = float((cov & (d_r < d_o - tau)).sum()) / max(1, int(cov.sum()))
    if n_seen == 0:
        return DepthCheck(0.0, 0.0, violation, len(xs))
    explained = float((seen & hit & (np.abs(d_r - d_o) < tau)).sum()) / n_seen
    return DepthCheck(explained * (1.0 - violation), explained, violation, len(xs))


#: Weight of the appearance agreement next to the depth score for ``select="depth+appearance"``: the agreement
#: breaks near-ties of the depth check without overruling a clearly better one. How 0.5 was chosen:
#: docs/inference.md#appearance-weight.
APPEARANCE_WEIGHT = 0.5


@dataclass(frozen=True)
class AppearanceCheck:
    """Result of :func:`appearance_agreement`: ``score`` the mean cosine in [-1, 1] over the ``points`` observed
    points that land within the radius of the model (``covered``: their fraction of all observed points)."""

    score: float
    covered: float
    points: int


def appearance_agreement(points: np.ndarray, features: np.ndarray, R: np.ndarray, t: np.ndarray, model_tree,
                         model_features: np.ndarray, diameter: float, radius_frac: float = 0.05) -> AppearanceCheck:
    """How well a pose matches what the object looks like: each observed point is mapped into the model frame
    by the pose, paired with its nearest model point, and the two appearance features are compared (cosine).

    points (M, 3) mm camera frame and their features (M, F) (``target_features``); R (3, 3), t (3,) mm model ->
    camera; model_tree: a ``cKDTree`` over the model points (Mq, 3) mm (``ModelIndex.tree``) whose features are
    model_features (Mq, F) (``query_features``, the same PCA). Points farther than ``radius_frac * diameter``
    from the model are left out (the pose does not explain them; the depth check scores that). Returns score 0
    when no point lands on the model.
    """
    P = np.asarray(points, dtype=np.float64)
    Fq = np.asarray(model_features, dtype=np.float64)
    Ft = np.asarray(features, dtype=np.float64)
    if len(P) != len(Ft):
        raise ValueError(f"{len(P)} points but {len(Ft)} features")
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    if len(P) == 0 or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        return AppearanceCheck(0.0, 0.0, 0)
    radius = radius_frac * float(diameter)
    # x_model = R^T (x_cam - t); the bound only prunes the search (points beyond it are left out anyway)
    d, idx = model_tree.query((P - t) @ R, distance_upper_bound=radius)
    ok = d < radius
    if not ok.any():
        return AppearanceCheck(0.0, 0.0, 0)
    a, b = Ft[ok], Fq[idx[ok]]
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return AppearanceCheck(float(cos.mean()), float(ok.mean()), int(ok.sum()))


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and principal axes (3, 3) (columns: unit eigenvectors of the covariance, ascending
    variance) of model points (M, 3), model frame (mm)."""
    P = np.asarray(points, dtype=np.float64)
    c = P.mean(axis=0)
    _, V = np.linalg.eigh(np.cov((P - c).T))
    return c, V


def turned_poses(R: np.ndarray, t: np.ndarray, centre: np.ndarray, axes: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pose (model -> camera, mm) turned by 180 deg about each principal axis of the model (``axes`` columns,
    through ``centre``, model frame), the model centre kept in place: three poses.

    These are the confusions a coarse estimate makes most often: a near-symmetric object seen from one side fits
    its visible surface almost as well turned over (docs/results.md#dense-refinement-and-turned-hypotheses).
    ``x_cam = R1 x + t1`` with ``R1 = R F``, ``F = 2 a a^T - I``.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    c = np.asarray(centre, dtype=np.float64).reshape(3)
    out = []
    for a in np.asarray(axes, dtype=np.float64).T:
        R1 = R @ (2.0 * np.outer(a, a) - np.eye(3))
        out.append((R1, t + R @ c - R1 @ c))
    return out
