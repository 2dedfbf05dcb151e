"""The first stage of inference: a request's mask (or box) and depth -> the target cloud T (camera frame, mm)."""

from __future__ import annotations

import numpy as np

from flose.inference.types import PoseRequest
from flose.samples import TargetCloud, check_units, lift_target


def mask_from_box(depth: np.ndarray, box, diameter: float) -> np.ndarray:
    """Coarse object mask from a box (x, y, w, h) px: the box pixels with depth within diameter / 2 of the median
    depth of the box's central third. depth (H, W) mm; returns (H, W) bool (empty when the box is off the image)."""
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


def lift_request(r: PoseRequest) -> TargetCloud:
    """The request's visible points (at least 16 with valid depth), normals, and the mask they came from (kept on the
    cloud: the appearance crop and the depth check need it). Raises FloseInputError naming the request's key, also
    when the points' extent disagrees with the diameter (:func:`flose.samples.check_units`: depth_scale or diameter
    units)."""
    depth = np.asarray(r.depth, dtype=np.float32)
    mask = np.asarray(r.mask, dtype=bool) if r.mask is not None else mask_from_box(depth, r.box, r.diameter)
    where = str(r.key) if r.key is not None else ""
    tc = lift_target(depth, r.camera.K, mask, min_points=16, where=where)
    check_units(tc, r.diameter, where)  # depth_scale off by 10x gives a failed pose with that reason, not nonsense
    tc.mask = mask
    return tc
