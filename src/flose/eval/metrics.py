"""BOP 2019 pose-error functions: MSSD, MSPD and VSD, equivalent to the BOP toolkit.

The reference functions, as the toolkit's ``pose_error.py`` defines them; their exact accelerated batch versions
are in :mod:`flose.eval.metrics_batch` (checked against these in ``tests/eval/test_metrics_vectors.py``).

Pure numpy, float64. Poses follow :mod:`flose.conventions`: ``x_cam = R @ x_model + t``, R (3, 3),
t (3,) in mm; K (3, 3) pixels. ``pts`` are the model vertices (V, 3) in mm (BOP uses *all*
vertices of the evaluation model). ``(Rs, ts)`` are the symmetry transforms of
:func:`flose.geometry.symmetry.symmetry_transformations`: Rs (S, 3, 3), ts (S, 3) mm, identity
included.

MSSD (mm)
    ``min_s max_x || (R_est x + t_est) - (R_gt (Rs_s x + ts_s) + t_gt) ||``.
MSPD (px)
    The same with both points projected by K (``proj(p) = (K p)[:2] / (K p)[2]``). The BOP
    threshold is in px of a 640-px-wide image (scale by 640 / width before thresholding).
VSD
    See :func:`vsd_from_depths`.

"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from flose.geometry.camera import sphere_bbox

__all__ = [
    "mssd",
    "mspd",
    "depth_to_dist",
    "vsd_from_depths",
    "vsd",
    "spheres_overlap",
    "sphere_projections_overlap",
    "projected_sphere_roi",
]

#: Upper bound of the number of float64 vertex-pair values held at once by the batched code.
_CHUNK_ELEMS = 1 << 21


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------
def _R(R) -> np.ndarray:
    return np.asarray(R, dtype=np.float64).reshape(3, 3)


def _t(t) -> np.ndarray:
    return np.asarray(t, dtype=np.float64).reshape(3)


def _syms(Rs, ts) -> tuple[np.ndarray, np.ndarray]:
    Rs = np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3)
    ts = np.asarray(ts, dtype=np.float64).reshape(-1, 3)
    if len(Rs) != len(ts) or len(Rs) == 0:
        raise ValueError(f"Rs and ts must be non-empty and of equal length, got {len(Rs)} and {len(ts)}")
    return Rs, ts


def _pts(pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"pts must be (V, 3) with V > 0, got shape {pts.shape}")
    return pts


# ----------------------------------------------------------------------------------------------
# Scalar reference implementations
# ----------------------------------------------------------------------------------------------
def _sym_chunks(S: int, V: int):
    step = max(1, _CHUNK_ELEMS // max(1, V))
    for s0 in range(0, S, step):
        yield slice(s0, min(S, s0 + step))


def mssd(R_est, t_est, R_gt, t_gt, pts, Rs, ts) -> float:
    """Maximum Symmetry-aware Surface Distance (mm) of one estimate (BOP ``pose_error.mssd``).

    R_est, R_gt: (3, 3); t_est, t_gt: (3,) mm; pts: (V, 3) mm model vertices;
    Rs: (S, 3, 3), ts: (S, 3) mm symmetry transforms. Brute force over all symmetries and
    vertices (the reference for :func:`flose.eval.metrics_batch.mssd_batch`).
    """
    R_est, t_est, R_gt, t_gt = _R(R_est), _t(t_est), _R(R_gt), _t(t_gt)
    pts = _pts(pts)
    Rs, ts = _syms(Rs, ts)
    pts_est = pts @ R_est.T + t_est  # (V, 3)
    best = math.inf
    for sl in _sym_chunks(len(Rs), len(pts)):
        R_sym = np.einsum("ij,sjk->sik", R_gt, Rs[sl])  # (s, 3, 3)
        t_sym = ts[sl] @ R_gt.T + t_gt  # (s, 3)
        pts_gt = np.einsum("vj,sij->svi", pts, R_sym) + t_sym[:, None, :]
        d = np.sqrt(np.sum((pts_est[None] - pts_gt) ** 2, axis=2)).max(axis=1)
        best = min(best, float(d.min()))
    return best


def _project(P: np.ndarray) -> np.ndarray:
    """(..., 3) homogeneous image points -> (..., 2) pixels."""
    return P[..., :2] / P[..., 2:3]


def mspd(R_est, t_est, R_gt, t_gt, K, pts, Rs, ts) -> float:
    """Maximum Symmetry-aware Projection Distance (px) of one estimate (BOP ``pose_error.mspd``).

    Same arguments as :func:`mssd` plus K (3, 3). The raw value in px of the given image; BOP
    thresholds it after scaling by ``640 / image width``.
    """
    R_est, t_est, R_gt, t_gt = _R(R_est), _t(t_est), _R(R_gt), _t(t_gt)
    K = _R(K)
    pts = _pts(pts)
    Rs, ts = _syms(Rs, ts)
    proj_est = _project((pts @ R_est.T + t_est) @ K.T)  # (V, 2)
    best = math.inf
    for sl in _sym_chunks(len(Rs), len(pts)):
        R_sym = np.einsum("ij,sjk->sik", R_gt, Rs[sl])
        t_sym = ts[sl] @ R_gt.T + t_gt
        cam_gt = np.einsum("vj,sij->svi", pts, R_sym) + t_sym[:, None, :]
        proj_gt = _project(cam_gt @ K.T)  # (s, V, 2)
        d = np.sqrt(np.sum((proj_est[None] - proj_gt) ** 2, axis=2)).max(axis=1)
        best = min(best, float(d.min()))
    return best


# ----------------------------------------------------------------------------------------------
# VSD
# ----------------------------------------------------------------------------------------------
def depth_to_dist(depth: np.ndarray, K, offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Distance from the camera centre (float64 mm) of a z-depth map, as the BOP toolkit does.

    depth: (h, w) z in mm, 0 = missing; it may be the crop ``[y0:y0+h, x0:x0+w]`` of the full
    image with ``offset = (x0, y0)``. Pixel (x, y) of the full image has the ray
    ``((x - cx) / fx, (y - cy) / fy, 1)`` (pixel index, no half-pixel offset), so
    ``dist = sqrt((X d)^2 + (Y d)^2 + d^2)`` evaluated in float64 (``misc.depth_im_to_dist_im_fast``).
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    depth = np.asarray(depth)
    h, w = depth.shape
    x0, y0 = int(offset[0]), int(offset[1])
    pre_x = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])  # (w,)
    pre_y = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])  # (h,)
    return np.sqrt(
        np.multiply(pre_x[None, :], depth) ** 2
        + np.multiply(pre_y[:, None], depth) ** 2
        + depth.astype(np.float64) ** 2
    )


def _visib_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility: model pixel present and (not occluded beyond delta or no test depth).

    The difference is taken in float32, as in ``bop_toolkit_lib.visibility``.
    """
    d_diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= np.float32(delta), dist_test == 0), dist_model > 0)


def vsd_from_depths(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float | None,
    cost: str = "step",
    offset: tuple[int, int] = (0, 0),
) -> list[float]:
    """Visible Surface Discrepancy from three z-depth maps (BOP ``pose_error.vsd``, bop19 mode).

    depth_est, depth_gt: (h, w) rendered z-depth (mm, 0 = background) of the model in the
        estimated and the GT pose; depth_test: (h, w) test depth (mm, 0 = missing). The three
        must cover the same pixels: the whole image, or the crop ``[y0:y0+h, x0:x0+w]`` with
        ``offset = (x0, y0)``. Pixels where neither render has depth do not affect VSD, so any
        window containing both renders gives the full-image value.
    K: (3, 3). delta: visibility tolerance (mm; BOP 15). taus: misalignment tolerances.
    diameter: object diameter (mm) to normalise the distances by (BOP 2019), or None.
    cost: ``'step'`` (BOP: a pixel fails if its normalised distance is >= tau) or ``'tlinear'``.

    Returns one error in [0, 1] per tau: ``(failed + |union| - |intersection|) / |union|`` of
    the visibility masks; 1.0 for every tau if the union is empty.
    """
    shape = np.shape(depth_test)
    if np.shape(depth_est) != shape or np.shape(depth_gt) != shape:
        raise ValueError(
            f"depth maps differ in shape: est {np.shape(depth_est)}, gt {np.shape(depth_gt)}, test {shape}"
        )
    dist_test = depth_to_dist(depth_test, K, offset)
    dist_gt = depth_to_dist(depth_gt, K, offset)
    dist_est = depth_to_dist(depth_est, K, offset)

    visib_gt = _visib_mask(dist_test, dist_gt, delta)
    visib_est = np.logical_or(_visib_mask(dist_test, dist_est, delta), np.logical_and(visib_gt, dist_est > 0))

    inter = np.logical_and(visib_gt, visib_est)
    union_count = int(np.logical_or(visib_gt, visib_est).sum())
    comp_count = union_count - int(inter.sum())
    if union_count == 0:
        return [1.0] * len(taus)

    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if diameter is not None:
        dists /= float(diameter)

    errors = []
    for tau in taus:
        if cost == "step":
            fail = float(int(np.count_nonzero(dists >= tau)))
        elif cost == "tlinear":
            c = dists / tau
            c[c > 1.0] = 1.0
            fail = float(np.sum(c))
        else:
            raise ValueError(f"unknown VSD cost {cost!r} (use 'step' or 'tlinear')")
        errors.append((fail + comp_count) / float(union_count))
    return errors


def _nonzero_window(depth: np.ndarray, x0: int, y0: int):
    """Bounding box (x0, y0, x1, y1), end exclusive, of the non-zero pixels in full-image coords."""
    ys = np.nonzero(np.any(depth > 0, axis=1))[0]
    if len(ys) == 0:
        return None
    xs = np.nonzero(np.any(depth > 0, axis=0))[0]
    return (x0 + int(xs[0]), y0 + int(ys[0]), x0 + int(xs[-1]) + 1, y0 + int(ys[-1]) + 1)


def vsd(
    R_est,
    t_est,
    R_gt,
    t_gt,
    depth_test: np.ndarray,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float | None,
    render_depth: Callable,
    cost: str = "step",
) -> list[float]:
    """VSD of one estimate, rendering the model with a caller-supplied renderer.

    depth_test: (H, W) full test depth image (mm, 0 = missing); it defines the image size.
    render_depth(R, t): renders the model in pose (R (3, 3), t (3,) mm) with the camera K of this
        image and returns either a full-size (H, W) z-depth map (mm, 0 = background) or a tuple
        ``(depth (h, w), (x0, y0))`` meaning the crop ``[y0:y0+h, x0:x0+w]`` of the full image
        (pixels of the crop outside the image are ignored). A renderer that renders only a
        region of interest should cover the whole silhouette, e.g. with
        :func:`projected_sphere_roi`. Depth at pixel (x, y) should be sampled along the ray
        through the pixel centre, as the toolkit's OpenGL renderer does.

    The two renders are placed in one common window (the union of their non-zero bounding
    boxes) and passed to :func:`vsd_from_depths` with the matching crop of ``depth_test``.
    Other arguments as in :func:`vsd_from_depths`.
    """
    depth_test = np.asarray(depth_test)
    H, W = depth_test.shape
    renders = []
    for R, t in ((R_est, t_est), (R_gt, t_gt)):
        out = render_depth(_R(R), _t(t))
        if isinstance(out, tuple):
            d, (x0, y0) = out
        else:
            d, x0, y0 = out, 0, 0
        d = np.asarray(d)
        x0, y0 = int(x0), int(y0)
        # Clip the window to the image.
        cx0, cy0 = max(0, -x0), max(0, -y0)
        cx1, cy1 = min(d.shape[1], W - x0), min(d.shape[0], H - y0)
        if cx1 <= cx0 or cy1 <= cy0:
            renders.append((None, None, 0, 0))
            continue
        d = d[cy0:cy1, cx0:cx1]
        x0, y0 = x0 + cx0, y0 + cy0
        renders.append((d, _nonzero_window(d, x0, y0), x0, y0))
    boxes = [r[1] for r in renders if r[0] is not None and r[1] is not None]
    if not boxes:
        return [1.0] * len(taus)
    X0 = min(b[0] for b in boxes)
    Y0 = min(b[1] for b in boxes)
    X1 = max(b[2] for b in boxes)
    Y1 = max(b[3] for b in boxes)
    win = []
    for r in renders:
        dtype = np.float32 if r[0] is None else r[0].dtype
        canvas = np.zeros((Y1 - Y0, X1 - X0), dtype=dtype)
        if r[0] is not None and r[1] is not None:
            d, box, x0, y0 = r
            bx0, by0, bx1, by1 = box
            canvas[by0 - Y0:by1 - Y0, bx0 - X0:bx1 - X0] = d[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0]
        win.append(canvas)
    return vsd_from_depths(
        win[0], win[1], depth_test[Y0:Y1, X0:X1], K, delta, taus, diameter, cost=cost, offset=(X0, Y0)
    )


# ----------------------------------------------------------------------------------------------
# eval_calc_errors shortcuts and ROI helper
# ----------------------------------------------------------------------------------------------
def spheres_overlap(diameter: float, t_est, t_gt) -> bool:
    """``||t_est - t_gt|| < diameter``: the bounding spheres (radius diameter/2, centred at the
    model origins) overlap. BOP stores MSSD = +inf when they do not."""
    return bool(np.linalg.norm(_t(t_est) - _t(t_gt)) < diameter)


def sphere_projections_overlap(radius: float, t_est, t_gt) -> bool:
    """Whether the (approximate) projections of two spheres of ``radius`` (mm) centred at t_est
    and t_gt overlap (BOP ``misc.overlapping_sphere_projections``; BOP passes diameter / 2).

    Works in normalised image coordinates (no K): the centres project to ``(X/Z, Y/Z)`` and the
    projections overlap if their distance is ``< radius * (1/Z_est + 1/Z_gt)``. False if either
    Z is 0. BOP stores VSD = 1 for every tau when they do not overlap.
    """
    p1, p2 = _t(t_est), _t(t_gt)
    if p1[2] == 0 or p2[2] == 0:
        return False
    proj_dist = float(np.linalg.norm((p1 / p1[2])[:2] - (p2 / p2[2])[:2]))
    return proj_dist < radius * (1.0 / p1[2] + 1.0 / p2[2])


def projected_sphere_roi(K, centres, radius: float, width: int, height: int, pad: int = 2):
    """Pixel window ``(x0, y0, x1, y1)`` containing the projections of the spheres of ``radius`` (mm) around
    each of ``centres`` ((3,) or (N, 3) mm): the union of :func:`flose.geometry.camera.sphere_bbox` windows
    (the one implementation). Pass the model's bounding radius about its origin (the largest vertex norm),
    not diameter / 2. None if every window is empty.
    """
    wins = [sphere_bbox(c, radius, _R(K), int(width), int(height), margin=pad)
            for c in np.asarray(centres, dtype=np.float64).reshape(-1, 3)]
    wins = [w for w in wins if w is not None]
    if not wins:
        return None
    return (min(w[0] for w in wins), min(w[1] for w in wins), max(w[2] for w in wins), max(w[3] for w in wins))
