"""Raw BOP 2019 pose errors of estimates against one GT (MSSD, MSPD, VSD), with the shortcuts of the toolkit's
``eval_calc_errors.py``: MSSD is +inf when the bounding spheres of the two poses do not overlap, VSD is 1 when their
projections do not."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from flose.conventions import (
    VSD_DELTA_MM,
    VSD_TAUS,
)
from flose.eval import metrics, metrics_batch

__all__ = ["PoseErrors", "calc_pose_errors", "calc_pose_errors_batch"]


@dataclass(frozen=True)
class PoseErrors:
    """Raw (not normalised) errors of one estimate w.r.t. one GT, as BOP stores them.

    mssd: mm (+inf under the sphere shortcut). mspd: px of the test image.
    vsd: one value per tau (in the order of the taus used by :func:`compute_scores`).
    A value may be None if that error type is not evaluated (the type then scores 0 recall).
    """

    mssd: float | None
    mspd: float | None
    vsd: tuple[float, ...] | None


def calc_pose_errors(R_est, t_est, R_gt, t_gt, **context) -> PoseErrors:
    """Raw BOP 2019 errors of one estimate w.r.t. one GT, with the ``eval_calc_errors`` shortcuts: the B = 1 case of
    :func:`calc_pose_errors_batch`, whose keyword arguments (pts, Rs, ts, K, diameter, depth_test, render_depth,
    delta, taus) it takes."""
    return calc_pose_errors_batch(np.asarray(R_est, dtype=np.float64)[None],
                                  np.asarray(t_est, dtype=np.float64).reshape(1, 3), R_gt, t_gt, **context)[0]


def calc_pose_errors_batch(
    R_est,
    t_est,
    R_gt,
    t_gt,
    *,
    pts: np.ndarray,
    Rs: np.ndarray,
    ts: np.ndarray,
    K,
    diameter: float,
    depth_test: np.ndarray | None = None,
    render_depth: Callable | None = None,
    delta: float = VSD_DELTA_MM,
    taus: Sequence[float] = VSD_TAUS,
    support_pts: np.ndarray | None = None,
) -> list[PoseErrors]:
    """Raw BOP 2019 errors, with the ``eval_calc_errors`` shortcuts, of B estimates (R_est (B, 3, 3), t_est (B, 3))
    against one GT.

    pts (V, 3) mm, Rs/ts from :func:`flose.geometry.symmetry.symmetry_transformations`, K (3, 3), diameter mm. VSD
    needs ``depth_test`` (H, W) mm and ``render_depth`` (see :func:`flose.eval.metrics.vsd`); without them ``vsd`` is
    None. support_pts: :func:`flose.eval.metrics_batch.mssd_support_points` of pts, when the caller has them. The GT:
    R_gt (3, 3), t_gt (3,). Returns B :class:`PoseErrors`."""
    Re = np.asarray(R_est, dtype=np.float64).reshape(-1, 3, 3)
    te = np.asarray(t_est, dtype=np.float64).reshape(-1, 3)
    Rg = np.asarray(R_gt, dtype=np.float64).reshape(3, 3)
    tg = np.asarray(t_gt, dtype=np.float64).reshape(3)
    B = len(Re)
    if support_pts is None:
        support_pts = metrics_batch.mssd_support_points(pts)

    over = np.array([metrics.spheres_overlap(diameter, te[b], tg) for b in range(B)], dtype=bool)
    mssd = np.full(B, np.inf)
    if over.any():
        mssd[over] = metrics_batch.mssd_batch(Re[over], te[over], Rg, tg, pts, Rs, ts, support_pts=support_pts)
    mspd = metrics_batch.mspd_batch(Re, te, Rg, tg, K, pts, Rs, ts)

    out = []
    for b in range(B):
        vsd = None
        if depth_test is not None and render_depth is not None:
            if not metrics.sphere_projections_overlap(0.5 * diameter, te[b], tg):
                vsd = tuple([1.0] * len(taus))
            else:
                vsd = tuple(metrics.vsd(Re[b], te[b], Rg, tg, depth_test, K, delta, taus, diameter, render_depth))
        out.append(PoseErrors(mssd=float(mssd[b]), mspd=float(mspd[b]), vsd=vsd))
    return out
