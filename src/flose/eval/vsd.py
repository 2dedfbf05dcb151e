"""VSD of many estimates against one GT, equal bit for bit to :func:`flose.eval.metrics.vsd` per estimate.

:func:`flose.eval.metrics.vsd` places both renders in their common window and recomputes the distance maps of the
test depth, the GT render and the estimate render, then loops over the taus. Every quantity there is per pixel
(distance maps, visibility masks) or a count of pixels, so the same numbers come from pieces computed once:

* the test distance map once per image and object, on the union of the render windows (:func:`test_dist`);
* the GT's distance map and visibility mask once per GT instance, on the bounding box of its render
  (:func:`gt_state`);
* per estimate, only the estimate's own bounding box: ``|union| = |visib_gt| + |visib_est| - |inter|`` (the estimate's
  visibility mask is empty outside its box), and the failed-pixel counts of all taus at once.

The pixels of the intersection are visited in the same row-major order as in the common window, so even the
``tlinear`` sum is the same float. Units: depths and distances in mm, K (3, 3) pixels, errors in [0, 1].

Render windows: :func:`render_windows` gives a window containing the object's silhouette that is usually much smaller
than the projected bounding sphere: the bounding box of the projected vertices of the model's convex hull. VSD does
not depend on the window as long as it contains the silhouette (pixels outside render 0).

The test distance map may be given on a part of the image only, ``(dist (h, w), (x0, y0))`` (:func:`test_dist`):
pixels outside it are ignored, like pixels outside the image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flose.geometry.camera import sphere_bbox
from flose.eval.metrics import _visib_mask, depth_to_dist

__all__ = ["GTState", "image_dist", "test_dist", "gt_state", "vsd_against_gt", "render_windows"]


def image_dist(depth_test: np.ndarray, K) -> np.ndarray:
    """(H, W) float64 distance map (mm) of a full test depth image: :func:`depth_to_dist` with offset (0, 0)."""
    return depth_to_dist(depth_test, K, (0, 0))


def test_dist(depth_test: np.ndarray, K, window) -> tuple[np.ndarray, tuple[int, int]]:
    """``(dist (h, w) float64 mm, (x0, y0))``: the distance map of the test depth (H, W) on ``window`` (x0, y0, x1,
    y1), equal pixel for pixel to the full :func:`image_dist` (each pixel's value depends on that pixel only)."""
    x0, y0, x1, y1 = (int(v) for v in window)
    return depth_to_dist(depth_test[y0:y1, x0:x1], K, (x0, y0)), (x0, y0)


def _region(dist_test):
    """(dist, x0, y0) of a full (H, W) map or a ``(dist, (x0, y0))`` part."""
    if isinstance(dist_test, tuple):
        d, (x0, y0) = dist_test
        return d, int(x0), int(y0)
    return dist_test, 0, 0


def _box(depth: np.ndarray, x0: int, y0: int):
    """Bounding box (x0, y0, x1, y1), end exclusive, of the non-zero pixels of a crop at (x0, y0); None if empty."""
    rows = np.any(depth > 0, axis=1)
    if not rows.any():
        return None
    ys = np.nonzero(rows)[0]
    xs = np.nonzero(np.any(depth > 0, axis=0))[0]
    return (x0 + int(xs[0]), y0 + int(ys[0]), x0 + int(xs[-1]) + 1, y0 + int(ys[-1]) + 1)


def _clipped_box(render, rx0: int, ry0: int, rx1: int, ry1: int):
    """(depth on its non-zero box, box) of a render ``(depth (h, w), (x0, y0))`` clipped to the region [rx0, rx1) x
    [ry0, ry1); (None, None) if nothing non-zero is left."""
    if render is None:
        return None, None
    d, (x0, y0) = render
    d, x0, y0 = np.asarray(d), int(x0), int(y0)
    cx0, cy0 = max(0, rx0 - x0), max(0, ry0 - y0)
    cx1, cy1 = min(d.shape[1], rx1 - x0), min(d.shape[0], ry1 - y0)
    if cx1 <= cx0 or cy1 <= cy0:
        return None, None
    d, x0, y0 = d[cy0:cy1, cx0:cx1], x0 + cx0, y0 + cy0
    box = _box(d, x0, y0)
    if box is None:
        return None, None
    return d[box[1] - y0:box[3] - y0, box[0] - x0:box[2] - x0], box


@dataclass(frozen=True)
class GTState:
    """What VSD needs of one GT render, computed once: ``box`` (x0, y0, x1, y1) of its non-zero pixels (None: the
    render is empty), ``dist`` (h, w) float64 mm and ``visib`` (h, w) bool on that box, ``count`` = visib.sum()."""

    box: tuple[int, int, int, int] | None
    dist: np.ndarray | None
    visib: np.ndarray | None
    count: int


def gt_state(render, dist_test, K, delta: float) -> GTState:
    """:class:`GTState` of a GT render ``(depth (h, w) mm float32, (x0, y0))`` (a crop of the full image) against the
    test distance map dist_test (:func:`image_dist`, or a part of it from :func:`test_dist`: render pixels outside it
    are ignored); delta mm."""
    dt, tx0, ty0 = _region(dist_test)
    d, box = _clipped_box(render, tx0, ty0, tx0 + dt.shape[1], ty0 + dt.shape[0])
    if box is None:
        return GTState(None, None, None, 0)
    bx0, by0, bx1, by1 = box
    dist = depth_to_dist(d, K, (bx0, by0))
    visib = _visib_mask(dt[by0 - ty0:by1 - ty0, bx0 - tx0:bx1 - tx0], dist, delta)
    return GTState(box, dist, visib, int(np.count_nonzero(visib)))


def vsd_against_gt(
    gt: GTState,
    renders_est: Sequence,
    dist_test,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float | None,
    cost: str = "step",
) -> np.ndarray:
    """VSD of B estimates against one GT: (B, len(taus)) float64, row b equal to :func:`flose.eval.metrics.vsd` of
    estimate b (same arguments: delta mm, diameter mm or None, cost 'step' or 'tlinear').

    gt: :func:`gt_state` of the GT render. renders_est: B renders ``(depth (h, w) mm, (x0, y0))`` (crops of the full
    image; None or an empty render = the object is not visible). dist_test: as in :func:`gt_state` (the same one).
    """
    if cost not in ("step", "tlinear"):
        raise ValueError(f"unknown VSD cost {cost!r} (use 'step' or 'tlinear')")
    dt, tx0, ty0 = _region(dist_test)
    taus = np.asarray(taus, dtype=np.float64)
    out = np.ones((len(renders_est), len(taus)))
    for b, r in enumerate(renders_est):
        d, box = _clipped_box(r, tx0, ty0, tx0 + dt.shape[1], ty0 + dt.shape[0])
        if box is None:
            # no estimate pixels: union = visible GT, no intersection -> 1 (or 1 for an empty union)
            continue
        ex0, ey0, ex1, ey1 = box
        dist_est = depth_to_dist(d, K, (ex0, ey0))
        # the GT's visibility and distances on the estimate's box (zero / unused outside the GT's box)
        vg = np.zeros(d.shape, dtype=bool)
        dg = np.zeros(d.shape)
        if gt.box is not None:
            ix0, iy0 = max(ex0, gt.box[0]), max(ey0, gt.box[1])
            ix1, iy1 = min(ex1, gt.box[2]), min(ey1, gt.box[3])
            if ix1 > ix0 and iy1 > iy0:
                gs = (slice(iy0 - gt.box[1], iy1 - gt.box[1]), slice(ix0 - gt.box[0], ix1 - gt.box[0]))
                es = (slice(iy0 - ey0, iy1 - ey0), slice(ix0 - ex0, ix1 - ex0))
                vg[es] = gt.visib[gs]
                dg[es] = gt.dist[gs]
        present = dist_est > 0
        visib_est = _visib_mask(dt[ey0 - ty0:ey1 - ty0, ex0 - tx0:ex1 - tx0], dist_est, delta) | (vg & present)
        inter = vg & visib_est
        n_inter = int(np.count_nonzero(inter))
        union = gt.count + int(np.count_nonzero(visib_est)) - n_inter
        if union == 0:
            continue
        comp = union - n_inter
        dists = np.abs(dg[inter] - dist_est[inter])
        if diameter is not None:
            dists /= float(diameter)
        if cost == "step":
            fail = np.count_nonzero(dists[:, None] >= taus[None, :], axis=0).astype(np.float64)
        else:
            fail = np.array([float(np.sum(np.minimum(dists / tau, 1.0))) for tau in taus])
        out[b] = (fail + comp) / float(union)
    return out


def render_windows(K, Rs, ts, hull_pts: np.ndarray, radius: float, width: int, height: int, margin: int = 2) -> list:
    """Per pose (Rs (N, 3, 3), ts (N, 3) mm) a pixel window ``(x0, y0, x1, y1)`` (end exclusive) containing every
    pixel whose ray hits the model, for samples at up to 1 px from the pixel index (any pixel offset in [0, 1)); None
    where the object is outside the image.

    hull_pts: (V', 3) mm, points whose convex hull contains the model (its vertices, or their hull's vertices:
    :func:`flose.eval.metrics_batch.mssd_support_points`); radius: the largest vertex norm (mm). A hit point lies in that
    hull, so its projection lies in the hull of the projected points: the window is their bounding box (plus
    ``margin`` px), intersected with the projected bounding sphere's window
    (:func:`flose.geometry.camera.sphere_bbox`, used alone for a pose with a point not in front of the camera).
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    Rs = np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3)
    ts = np.asarray(ts, dtype=np.float64).reshape(-1, 3)
    X = np.asarray(hull_pts, dtype=np.float64)
    cam = np.einsum("vj,nij->nvi", X, Rs) + ts[:, None, :]  # (N, V', 3)
    ok = np.all(cam[..., 2] > 1e-6, axis=1)
    z = np.where(cam[..., 2] > 1e-6, cam[..., 2], 1.0)
    u = (cam @ K[0]) / z
    v = (cam @ K[1]) / z
    lo_u, hi_u = np.floor(u.min(axis=1)) - margin, np.ceil(u.max(axis=1)) + margin + 1
    lo_v, hi_v = np.floor(v.min(axis=1)) - margin, np.ceil(v.max(axis=1)) + margin + 1
    out = []
    for n in range(len(ts)):
        win = sphere_bbox(ts[n], radius, K, width, height, margin=margin)
        if win is not None and ok[n]:
            win = (max(win[0], int(lo_u[n])), max(win[1], int(lo_v[n])), min(win[2], int(hi_u[n])),
                   min(win[3], int(hi_v[n])))
            if win[0] >= win[2] or win[1] >= win[3]:
                win = None
        out.append(win)
    return out
