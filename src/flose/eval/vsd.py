"""VSD of many estimates against one GT, equal bit for bit to :func:`flose.eval.metrics.vsd` per estimate.

:func:`flose.eval.metrics.vsd` places both renders in their common window and recomputes the distance maps of the
test depth, the GT render and the estimate render, then loops over the taus. Every quantity there is per pixel
(distance maps, visibility masks) or a count of pixels, so the same numbers come from pieces computed once:

* the test distance map once per image (:func:`image_dist`), cropped where needed;
* the GT's distance map and visibility mask once per GT instance, on the bounding box of its render
  (:func:`gt_state`);
* per estimate, only the estimate's own bounding box: ``|union| = |visib_gt| + |visib_est| - |inter|`` (the estimate's
  visibility mask is empty outside its box), and the failed-pixel counts of all taus at once.

The pixels of the intersection are visited in the same row-major order as in the common window, so even the
``tlinear`` sum is the same float. Units: depths and distances in mm, K (3, 3) pixels, errors in [0, 1].

Render windows: :func:`render_window` gives a window containing the object's silhouette that is usually much smaller
than the projected bounding sphere: the bounding box of the projected corners of the model's axis-aligned box. VSD
does not depend on the window as long as it contains the silhouette (pixels outside render 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from flose.geometry.camera import sphere_bbox
from flose.eval.metrics import _visib_mask, depth_to_dist

__all__ = ["GTState", "image_dist", "gt_state", "vsd_against_gt", "render_window"]


def image_dist(depth_test: np.ndarray, K) -> np.ndarray:
    """(H, W) float64 distance map (mm) of a full test depth image: :func:`depth_to_dist` with offset (0, 0)."""
    return depth_to_dist(depth_test, K, (0, 0))


def _box(depth: np.ndarray, x0: int, y0: int):
    """Bounding box (x0, y0, x1, y1), end exclusive, of the non-zero pixels of a crop at (x0, y0); None if empty."""
    rows = np.any(depth > 0, axis=1)
    if not rows.any():
        return None
    ys = np.nonzero(rows)[0]
    xs = np.nonzero(np.any(depth > 0, axis=0))[0]
    return (x0 + int(xs[0]), y0 + int(ys[0]), x0 + int(xs[-1]) + 1, y0 + int(ys[-1]) + 1)


def _clip(depth: np.ndarray, x0: int, y0: int, W: int, H: int):
    """The part of a crop at (x0, y0) inside a W x H image, with its new offset; (None, 0, 0) if nothing is left."""
    cx0, cy0 = max(0, -x0), max(0, -y0)
    cx1, cy1 = min(depth.shape[1], W - x0), min(depth.shape[0], H - y0)
    if cx1 <= cx0 or cy1 <= cy0:
        return None, 0, 0
    return depth[cy0:cy1, cx0:cx1], x0 + cx0, y0 + cy0


@dataclass(frozen=True)
class GTState:
    """What VSD needs of one GT render, computed once: ``box`` (x0, y0, x1, y1) of its non-zero pixels (None: the
    render is empty), ``dist`` (h, w) float64 mm and ``visib`` (h, w) bool on that box, ``count`` = visib.sum()."""

    box: tuple[int, int, int, int] | None
    dist: np.ndarray | None
    visib: np.ndarray | None
    count: int


def gt_state(render, dist_test: np.ndarray, K, delta: float) -> GTState:
    """:class:`GTState` of a GT render ``(depth (h, w) mm float32, (x0, y0))`` (crop of the full image, parts outside
    it ignored) against the test distance map dist_test (H, W) (:func:`image_dist`); delta mm."""
    H, W = dist_test.shape
    d, (x0, y0) = render
    d, x0, y0 = _clip(np.asarray(d), int(x0), int(y0), W, H)
    box = None if d is None else _box(d, x0, y0)
    if box is None:
        return GTState(None, None, None, 0)
    bx0, by0, bx1, by1 = box
    dist = depth_to_dist(d[by0 - y0:by1 - y0, bx0 - x0:bx1 - x0], K, (bx0, by0))
    visib = _visib_mask(dist_test[by0:by1, bx0:bx1], dist, delta)
    return GTState(box, dist, visib, int(np.count_nonzero(visib)))


def vsd_against_gt(
    gt: GTState,
    renders_est: Sequence,
    dist_test: np.ndarray,
    K,
    delta: float,
    taus: Sequence[float],
    diameter: float | None,
    cost: str = "step",
) -> np.ndarray:
    """VSD of B estimates against one GT: (B, len(taus)) float64, row b equal to :func:`flose.eval.metrics.vsd` of
    estimate b (same arguments: delta mm, diameter mm or None, cost 'step' or 'tlinear').

    gt: :func:`gt_state` of the GT render. renders_est: B renders ``(depth (h, w) mm, (x0, y0))`` (crops of the full
    image; None or an empty render = the object is not visible). dist_test: (H, W) :func:`image_dist` of the test
    depth.
    """
    if cost not in ("step", "tlinear"):
        raise ValueError(f"unknown VSD cost {cost!r} (use 'step' or 'tlinear')")
    H, W = dist_test.shape
    taus = np.asarray(taus, dtype=np.float64)
    out = np.ones((len(renders_est), len(taus)))
    for b, r in enumerate(renders_est):
        box = None
        if r is not None:
            d, x0, y0 = _clip(np.asarray(r[0]), int(r[1][0]), int(r[1][1]), W, H)
            box = None if d is None else _box(d, x0, y0)
        if box is None:
            # no estimate pixels: union = visible GT, no intersection -> 1 (or 1 for an empty union)
            continue
        ex0, ey0, ex1, ey1 = box
        d = d[ey0 - y0:ey1 - y0, ex0 - x0:ex1 - x0]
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
        visib_est = _visib_mask(dist_test[ey0:ey1, ex0:ex1], dist_est, delta) | (vg & present)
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


def render_window(K, R, t, bounds: np.ndarray, radius: float, width: int, height: int, margin: int = 2):
    """Pixel window ``(x0, y0, x1, y1)`` (end exclusive) containing every pixel whose ray hits the model in pose
    (R (3, 3), t (3,) mm), for samples at up to 1 px from the pixel index (any pixel offset in [0, 1)).

    bounds: (2, 3) mm, the min and max corner of the model's axis-aligned box; radius: the largest vertex norm (mm).
    The bounding box of the box's projected corners (a hit point lies in the box, so its projection in their convex
    hull), intersected with the projected bounding sphere's window (:func:`flose.geometry.camera.sphere_bbox`,
    which is used alone when a corner is not in front of the camera). None if the object is outside the image.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    win = sphere_bbox(t, radius, K, width, height, margin=margin)
    if win is None:
        return None
    b = np.asarray(bounds, dtype=np.float64)
    corners = np.stack(np.meshgrid(b[:, 0], b[:, 1], b[:, 2], indexing="ij"), axis=-1).reshape(8, 3)
    cam = corners @ np.asarray(R, dtype=np.float64).reshape(3, 3).T + t
    if not np.all(cam[:, 2] > 1e-6):
        return win
    uv = cam @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    x0 = max(win[0], int(np.floor(uv[:, 0].min())) - margin)
    y0 = max(win[1], int(np.floor(uv[:, 1].min())) - margin)
    x1 = min(win[2], int(np.ceil(uv[:, 0].max())) + margin + 1)
    y1 = min(win[3], int(np.ceil(uv[:, 1].max())) + margin + 1)
    if x0 >= x1 or y0 >= y1:
        return None
    return (x0, y0, x1, y1)
