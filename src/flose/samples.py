"""Frame + object -> point samples for the networks (training and inference).

This module is THE place where point clouds are normalised and where the normalisation is undone
(:class:`Normalisation`). Conventions (see :mod:`flose.conventions`):

* ``Q`` (N, 3): points on the model surface, model frame, normalised ``(p - centre_q) / scale``;
* ``T`` (N, 3): points lifted from the depth image inside the mask, camera frame, normalised
  ``(p - centre_t) / scale`` with ``centre_t`` the centroid of the observed points;
* ``T^r`` (N, 3): ``T`` moved into the model frame with the GT pose, normalised like ``Q``;
* ``scale`` = the object diameter (mm), so unit 1 = one diameter.

Overlap labels (eps = 1 % of the diameter, as the paper) are computed against the *dense* clouds,
not the N-point subsamples: ``y_q[i] = 1`` if a point of the full-resolution ``T^r`` (every mask
pixel) is within eps of ``Q[i]``; ``y_t[j] = 1`` if the model surface (exact mesh distance) is within eps of
``T^r[j]``. With N ~ 1000 points on a whole object the
spacing of the subsamples is several % of the diameter, so labels between subsamples would be
almost all 0 at eps = 1 %.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flose.types import ObjectModel
from flose.errors import FloseInputError, import_open3d
from flose.geometry.camera import depth_to_points
from flose.geometry.pointcloud import estimate_normals, resample_indices, sample_surface


@dataclass(frozen=True)
class Normalisation:
    """Map between mm and the networks' normalised units. centre_q: (3,) mm, model frame;
    centre_t: (3,) mm, camera frame; scale: mm per unit (the object diameter)."""

    centre_q: np.ndarray
    centre_t: np.ndarray
    scale: float

    def query(self, p_mm: np.ndarray) -> np.ndarray:
        return ((np.asarray(p_mm) - self.centre_q) / self.scale).astype(np.float32)

    def target(self, p_mm: np.ndarray) -> np.ndarray:
        return ((np.asarray(p_mm) - self.centre_t) / self.scale).astype(np.float32)

    def query_to_mm(self, x: np.ndarray) -> np.ndarray:
        """Normalised query-frame coordinates (e.g. the flow's T_hat) -> model frame, mm."""
        return np.asarray(x, dtype=np.float64) * self.scale + self.centre_q

    def target_to_mm(self, x: np.ndarray) -> np.ndarray:
        """Normalised target coordinates -> camera frame, mm."""
        return np.asarray(x, dtype=np.float64) * self.scale + self.centre_t


@dataclass
class QuerySet:
    """Dense model-surface sample of one object (model frame, mm), drawn once with a fixed seed.

    points (M,3) mm, normals (M,3); features (M,G) appearance features or None (filled by the
    appearance stage, indexed like ``points``).
    """

    obj_id: int
    diameter: float
    points: np.ndarray
    normals: np.ndarray
    features: np.ndarray | None = None
    model: ObjectModel | None = None
    _scene: object = field(default=None, repr=False)

    @staticmethod
    def build(model: ObjectModel, diameter: float, n: int = 8192, seed: int = 0) -> "QuerySet":
        rng = np.random.default_rng([seed, int(model.obj_id)])
        p, nrm, _ = sample_surface(model, n, rng)
        return QuerySet(int(model.obj_id), float(diameter), p, nrm, model=model)

    def surface_distance(self, pts_mm: np.ndarray) -> np.ndarray:
        """Unsigned distance (mm) from model-frame points to the mesh surface (Open3D), or to the dense sample."""
        if self.model is None:
            from scipy.spatial import cKDTree

            return cKDTree(self.points).query(pts_mm, k=1)[0]
        o3d = import_open3d()

        if self._scene is None:
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(o3d.core.Tensor(self.model.vertices.astype(np.float32)),
                             o3d.core.Tensor(self.model.faces.astype(np.uint32)))
            self._scene = sc
        return self._scene.compute_distance(o3d.core.Tensor(np.asarray(pts_mm, dtype=np.float32))).numpy()


@dataclass
class TargetCloud:
    """The observed points of one object instance, full resolution (mm, camera frame).

    points (M,3), normals (M,3) (PCA, facing the camera), pixels (M,2) int (u, v),
    edge_dist (M,) float: signed distance (px) to the mask border, > 0 inside the mask and <= 0 for a
    ring of pixels just outside it (kept so that augmentation can dilate the mask as well as erode it).
    features (M, F) or None; mask (H, W) bool or None.
    """

    points: np.ndarray
    normals: np.ndarray
    pixels: np.ndarray
    edge_dist: np.ndarray
    features: np.ndarray | None = None
    mask: np.ndarray | None = None  # (H, W) bool object mask it was lifted from (inference: the appearance crop)

    def inside(self, erode_px: float = 0.0) -> np.ndarray:
        return self.edge_dist > erode_px


def lift_target(depth_mm: np.ndarray, K: np.ndarray, mask: np.ndarray, ring_px: int = 3, min_points: int = 16,
                where: str = "") -> TargetCloud:
    """Lift the masked pixels with valid depth (plus a ``ring_px`` ring outside the mask) to 3D.

    Raises FloseInputError (naming ``where``) if the mask is empty or holds fewer than ``min_points``
    pixels with valid depth.
    """
    from scipy.ndimage import distance_transform_edt

    mask = np.asarray(mask, dtype=bool)
    if mask.shape != depth_mm.shape:
        raise FloseInputError(where or None, f"mask shape {mask.shape} differs from depth shape {depth_mm.shape}",
                              "masks must be full-image")
    n_mask = int(mask.sum())
    if n_mask == 0:
        raise FloseInputError(where or None, "empty mask", "check the mask file / detection")
    valid = np.isfinite(depth_mm) & (depth_mm > 0)
    n_valid = int((mask & valid).sum())
    if n_valid < min_points:
        raise FloseInputError(where or None, f"mask has {n_valid} pixels with valid depth (of {n_mask})",
                              f"need >= {min_points}; is the depth registered to the RGB and in mm (depth_scale)?")
    # signed distance to the border within a crop around the mask
    ys, xs = np.nonzero(mask)
    y0, y1 = max(ys.min() - ring_px - 1, 0), min(ys.max() + ring_px + 2, mask.shape[0])
    x0, x1 = max(xs.min() - ring_px - 1, 0), min(xs.max() + ring_px + 2, mask.shape[1])
    m = mask[y0:y1, x0:x1]
    din = distance_transform_edt(m)
    dout = distance_transform_edt(~m)
    sd = np.where(m, din, 1.0 - dout)  # inside: >= 1; the first outside ring: 0, then -1, ...
    keep = (sd > -ring_px + 0.5) & valid[y0:y1, x0:x1]
    # the ring must not reach far behind the object: drop outside pixels more than 10 % of the median depth away
    sub_depth = depth_mm[y0:y1, x0:x1]
    med = float(np.median(sub_depth[m & valid[y0:y1, x0:x1]]))
    keep &= m | (np.abs(sub_depth - med) < 0.1 * med)
    full = np.zeros_like(mask)
    full[y0:y1, x0:x1] = keep
    pts, pix = depth_to_points(depth_mm, K, full)
    ed = sd[pix[:, 1] - y0, pix[:, 0] - x0]
    nrm = estimate_normals(pts, towards=np.zeros(3))
    return TargetCloud(pts, nrm, pix, ed.astype(np.float32))


#: The robust extent of an object's observed points (norm of the 5-95 percentile range per axis) must lie within
#: these multiples of its diameter; outside, the depth (depth_scale) or the diameter is in other units.
UNITS_EXTENT_RANGE = (0.12, 3.0)


def observed_extent(tc: TargetCloud) -> float:
    """Robust extent (mm) of the points inside the mask: the norm of the 5-95 percentile range per axis."""
    pts = tc.points[tc.inside(0.0)]
    if len(pts) < 2:
        return float("nan")
    return float(np.linalg.norm(np.percentile(pts, 95, axis=0) - np.percentile(pts, 5, axis=0)))


def check_units(tc: TargetCloud, diameter: float, where: str = "") -> float:
    """Raise FloseInputError (naming ``where``) when the observed points span far more or far less than the
    object's diameter (:data:`UNITS_EXTENT_RANGE`): depth_scale off by 10x, depth in metres or 0.1 mm, or a
    diameter in other units. Returns the extent / diameter ratio."""
    ext = observed_extent(tc)
    ratio = ext / float(diameter)
    lo, hi = UNITS_EXTENT_RANGE
    if np.isfinite(ratio) and not lo <= ratio <= hi:
        raise FloseInputError(where or None, f"the object's visible points span {ext:.3g} mm, {ratio:.3g}x its diameter "
                              f"{float(diameter):.4g} mm: depth_scale or diameter units?",
                              "depth_mm = png * depth_scale (scene_camera.json / camera.json); diameter in mm "
                              "(models_info.json / object.json)", field="units")
    return ratio


@dataclass
class Augment:
    """Training-time perturbations of the observation (all off = identity).

    erode_px: max random mask erosion (px); dilate_px: max random dilation (uses the ring);
    depth_noise_mm: std of Gaussian noise added along the viewing ray; dropout_ball: probability of
    removing a random ball (radius up to 25 % of the diameter) of target points (occlusion-like).
    """

    erode_px: float = 2.0
    dilate_px: float = 2.0
    depth_noise_mm: float = 1.0
    dropout_ball: float = 0.3
    enabled: bool = True


@dataclass
class PointSample:
    """Network input for one object instance (float32 numpy). Shapes: N points per cloud.

    q, q_nrm: (N,3) normalised query points and normals; q_idx (N,) indices into the QuerySet.
    t, t_nrm: (N,3) normalised target points and normals; t_pix (N,2) pixels (u, v).
    t_r: (N,3) GT target in the normalised query frame, or None at inference.
    y_q, y_t: (N,) overlap labels {0,1}, or None at inference.
    feat_q, feat_t: (N,G) appearance features or None.
    """

    obj_id: int
    q: np.ndarray
    q_nrm: np.ndarray
    q_idx: np.ndarray
    t: np.ndarray
    t_nrm: np.ndarray
    t_pix: np.ndarray
    norm: Normalisation
    t_r: np.ndarray | None = None
    y_q: np.ndarray | None = None
    y_t: np.ndarray | None = None
    feat_q: np.ndarray | None = None
    feat_t: np.ndarray | None = None
    meta: dict = field(default_factory=dict)


def make_sample(qs: QuerySet, tc: TargetCloud, n_points: int, rng: np.random.Generator,
                R_gt: np.ndarray | None = None, t_gt: np.ndarray | None = None, augment: Augment | None = None,
                eps_frac: float = 0.01, centre_q: np.ndarray | None = None) -> PointSample:
    """Subsample N query and N target points, normalise, and (with a GT pose) compute T^r and labels."""
    from scipy.spatial import cKDTree

    scale = qs.diameter
    sel = tc.inside(0.0)
    pts, nrm = tc.points, tc.normals
    if augment is not None and augment.enabled:
        e = rng.uniform(-augment.dilate_px, augment.erode_px)
        sel = tc.edge_dist > e
        if sel.sum() < 16:
            sel = tc.inside(0.0)
        if augment.dropout_ball > 0 and rng.random() < augment.dropout_ball:
            c = pts[sel][rng.integers(sel.sum())]
            r = rng.uniform(0.05, 0.25) * scale
            keep = np.linalg.norm(pts - c, axis=1) > r
            if (sel & keep).sum() >= max(16, 0.3 * sel.sum()):
                sel = sel & keep
        if augment.depth_noise_mm > 0:
            ray = pts / np.linalg.norm(pts, axis=1, keepdims=True)
            pts = pts + ray * rng.normal(0, augment.depth_noise_mm, size=(len(pts), 1))
    idx_all = np.nonzero(sel)[0]
    if len(idx_all) == 0:
        raise FloseInputError(None, "no target points left", "mask/depth empty")
    ti = idx_all[resample_indices(len(idx_all), n_points, rng)]
    qi = resample_indices(len(qs.points), n_points, rng)
    c_t = pts[ti].mean(0)
    c_q = np.zeros(3) if centre_q is None else np.asarray(centre_q, dtype=np.float64)
    norm = Normalisation(c_q, c_t, scale)
    s = PointSample(
        obj_id=qs.obj_id, q=norm.query(qs.points[qi]), q_nrm=qs.normals[qi].astype(np.float32), q_idx=qi,
        t=norm.target(pts[ti]), t_nrm=nrm[ti].astype(np.float32), t_pix=tc.pixels[ti].astype(np.int32), norm=norm,
        feat_q=None if qs.features is None else qs.features[qi].astype(np.float32),
        feat_t=None if tc.features is None else tc.features[ti].astype(np.float32),
    )
    if R_gt is not None:
        R_gt = np.asarray(R_gt, dtype=np.float64)
        t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
        tr_full_mm = (pts[idx_all] - t_gt) @ R_gt  # R^T (p - t), model frame
        tr_mm = (pts[ti] - t_gt) @ R_gt
        s.t_r = norm.query(tr_mm)
        eps = eps_frac * scale
        d_q, _ = cKDTree(tr_full_mm).query(qs.points[qi], k=1)
        d_t = qs.surface_distance(tr_mm)
        s.y_q = (d_q <= eps).astype(np.float32)
        s.y_t = (d_t <= eps).astype(np.float32)
    return s


def partial_turn(R_gt: np.ndarray, w: float) -> np.ndarray:
    """(3, 3) rotation ``exp(w log(R_gt^T))``: the share ``w`` in [0, 1] of the geodesic from the identity
    (``w = 0``) to ``R_gt^T`` (``w = 1``), which turns camera-frame directions into the model frame's.
    ``R_gt`` (3, 3): the GT rotation, model -> camera."""
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(np.asarray(R_gt, dtype=np.float64).T).as_rotvec()
    return Rotation.from_rotvec(float(w) * rv).as_matrix()


def turn_target(s: PointSample, R: np.ndarray) -> None:
    """Turn a training sample's target cloud ``T`` (and its normals) in place by ``R`` (3, 3) about T's centroid,
    the origin of the normalised target frame. With ``R = partial_turn(R_gt, 1)`` T becomes ``T^r`` minus its
    centroid (exactly, whatever the augmentation: both come from the same points). ``T^r``, the labels, pixels
    and features are not changed, and ``s.norm.target_to_mm`` no longer maps T back to the camera: a training
    curriculum only (``TrainConfig.rot_curriculum``), never for inference."""
    R = np.asarray(R, dtype=np.float64)
    c = s.t.mean(0, dtype=np.float64)
    s.t = ((s.t - c) @ R.T + c).astype(np.float32)
    s.t_nrm = (s.t_nrm @ R.T).astype(np.float32)
