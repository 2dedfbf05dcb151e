"""BOP 2019 pose-error functions: MSSD, MSPD and VSD, equivalent to the BOP toolkit.

One module on purpose, like the toolkit's ``pose_error.py``: the reference functions and their exact accelerated
batch versions sit side by side, so each acceleration can be checked against the function it replaces.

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

The batched versions compute exactly the same numbers (up to float rounding, ~1e-12) much
faster. They use two exact accelerations:

* MSSD: ``|A x + b|`` is convex in ``x``, so its maximum over the vertices is attained at a
  vertex of their convex hull; only hull vertices are evaluated.
* Both: branch and bound over the symmetries. The maximum over a vertex subset is a lower bound
  of the maximum over all vertices; a symmetry whose bound is not below the best full value so
  far cannot be the minimiser and is skipped. Symmetries are visited in increasing bound order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from flose.geometry.camera import sphere_bbox

__all__ = [
    "mssd",
    "mspd",
    "mssd_batch",
    "mspd_batch",
    "depth_to_dist",
    "vsd_from_depths",
    "vsd",
    "spheres_overlap",
    "sphere_projections_overlap",
    "projected_sphere_roi",
    "mssd_support_points",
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
    vertices (the reference for :func:`mssd_batch`).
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
# Batched implementations
# ----------------------------------------------------------------------------------------------
def mssd_support_points(pts) -> np.ndarray:
    """The vertices of the convex hull of ``pts`` (V', 3), enough for MSSD (exact).

    The maximum of the convex function ``|A x + b|`` over a point set is attained at a vertex of
    its convex hull, so MSSD over these points equals MSSD over all points. Falls back to all
    points for degenerate (flat, tiny) sets.
    """
    pts = _pts(pts)
    if len(pts) <= 8:
        return pts
    try:
        from scipy.spatial import ConvexHull

        hull = ConvexHull(pts)
        idx = np.unique(hull.vertices)
    except Exception:  # QhullError on flat / degenerate sets
        return pts
    return pts[idx]


def _fps_order(pts: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` points in deterministic farthest-point order (any prefix is well spread),
    starting at the point farthest from the centroid."""
    n = len(pts)
    k = min(k, n)
    c = pts.mean(axis=0)
    first = int(np.argmax(np.sum((pts - c) ** 2, axis=1)))
    idx = [first]
    dmin = np.sum((pts - pts[first]) ** 2, axis=1)
    dmin[first] = -1.0
    for _ in range(k - 1):
        i = int(np.argmax(dmin))
        if dmin[i] < 0:
            break
        idx.append(i)
        dmin = np.minimum(dmin, np.sum((pts - pts[i]) ** 2, axis=1))
        dmin[idx] = -1.0
    return np.array(idx, dtype=np.int64)


_FPS_CACHE: dict = {}


def _fps_order_cached(pts: np.ndarray, k: int) -> np.ndarray:
    """:func:`_fps_order`, remembered per point set (one per object in an evaluation; the same indices)."""
    key = (k, pts.shape, pts.tobytes())
    hit = _FPS_CACHE.get(key)
    if hit is None:
        if len(_FPS_CACHE) >= 64:
            _FPS_CACHE.clear()
        hit = _FPS_CACHE[key] = _fps_order(pts, k)
    return hit


class _PairEval:
    """Per-vertex squared errors of (estimate b, symmetry s) pairs.

    Holds R_est (B, 3, 3), t_est (B, 3), R_gt (G, 3, 3), t_gt (G, 3) with G in {1, B}, Rs, ts and
    an optional K (MSPD if given, MSSD otherwise). ``sqerr(b, s, X)`` returns (P, V) squared
    distances for the pairs (b[i], s[i]); ``lower_bounds(X)`` (shared GT only) returns (B, S)
    lower bounds of ``max_x sqerr`` over the subset X for all pairs.
    """

    def __init__(self, R_est, t_est, R_gt, t_gt, Rs, ts, K=None):
        self.Re, self.te, self.Rg, self.tg, self.Rs, self.ts = R_est, t_est, R_gt, t_gt, Rs, ts
        self.shared_gt = len(R_gt) == 1
        self.K = K

    def _gt(self, b, s):
        g = np.zeros_like(b) if self.shared_gt else b
        Rg = self.Rg[g]
        A = np.matmul(Rg, self.Rs[s])  # (P, 3, 3)
        c = np.einsum("pij,pj->pi", Rg, self.ts[s]) + self.tg[g]  # (P, 3)
        return A, c

    def sqerr(self, b, s, X):
        A, c = self._gt(b, s)
        P = len(b)
        XT = X.T  # (3, V)
        if self.K is None:
            # (R_e - A) x + (t_e - c), as one GEMM.
            D = (self.Re[b] - A).reshape(P * 3, 3)
            d = self.te[b] - c
            diff = (D @ XT).reshape(P, 3, -1) + d[:, :, None]
            return diff[:, 0] ** 2 + diff[:, 1] ** 2 + diff[:, 2] ** 2
        K = self.K
        He = (np.matmul(K, self.Re[b])).reshape(P * 3, 3)
        he = self.te[b] @ K.T
        Hg = (np.matmul(K, A)).reshape(P * 3, 3)
        hg = c @ K.T
        pe = (He @ XT).reshape(P, 3, -1) + he[:, :, None]
        pg = (Hg @ XT).reshape(P, 3, -1) + hg[:, :, None]
        du = pe[:, 0] / pe[:, 2] - pg[:, 0] / pg[:, 2]
        dv = pe[:, 1] / pe[:, 2] - pg[:, 1] / pg[:, 2]
        return du * du + dv * dv

    def max_sqerr(self, b, s, X, return_arg: bool = False):
        """(P,) max over X of the squared error, chunked over pairs (and the argmax if asked)."""
        out = np.empty(len(b))
        arg = np.empty(len(b), dtype=np.int64) if return_arg else None
        step = max(1, _CHUNK_ELEMS // max(1, len(X)))
        for p0 in range(0, len(b), step):
            sl = slice(p0, p0 + step)
            sq = self.sqerr(b[sl], s[sl], X)
            if return_arg:
                arg[sl] = np.argmax(sq, axis=1)
                out[sl] = np.take_along_axis(sq, arg[sl, None], axis=1)[:, 0]
            else:
                out[sl] = sq.max(axis=1)
        return (out, arg) if return_arg else out

    def _points(self, R, t, X):
        """Points whose squared distances define the error: camera points relative to t_gt
        (MSSD) or pixels relative to the projection of t_gt (MSPD). R (N, 3, 3), t (N, 3) ->
        (N, k, dim)."""
        cam = np.einsum("kj,nij->nki", X, R) + t[:, None, :]
        if self.K is None:
            return cam - self.tg[0]
        h = cam @ self.K.T
        c = self.K @ self.tg[0]
        return h[..., :2] / h[..., 2:3] - c[:2] / c[2]

    def lower_bounds(self, X):
        """(B, S) lower bounds of ``max_{x in X} sqerr`` for all pairs (shared GT).

        Uses ``|e - g|^2 = |e|^2 + |g|^2 - 2 e.g`` (one batched matmul) minus a margin far above
        its rounding error, so the values are guaranteed lower bounds.
        """
        assert self.shared_gt
        A = np.matmul(self.Rg[0], self.Rs)  # (S, 3, 3)
        c = self.ts @ self.Rg[0].T + self.tg[0]  # (S, 3)
        G = self._points(A, c, X).transpose(1, 2, 0)  # (k, dim, S)
        G2 = np.sum(G * G, axis=1)  # (k, S)
        B, S, k = len(self.Re), len(self.Rs), len(X)
        out = np.empty((B, S))
        step = max(1, _CHUNK_ELEMS // max(1, k * S))
        for b0 in range(0, B, step):
            sl = slice(b0, min(B, b0 + step))
            E = self._points(self.Re[sl], self.te[sl], X).transpose(1, 0, 2)  # (k, b, dim)
            E2 = np.sum(E * E, axis=2)  # (k, b)
            sq = E2[:, :, None] + G2[:, None, :] - 2.0 * np.matmul(E, G)  # (k, b, S)
            scale = E2.max(axis=0)[:, None] + G2.max(axis=0)[None, :]  # (b, S)
            out[sl] = sq.max(axis=0) - 1e-9 * scale - 1e-12
        out[~np.isfinite(out)] = -np.inf  # never prune on non-finite bounds
        return out


def _batch_inputs(R_est, t_est, R_gt, t_gt, Rs, ts):
    Re = np.asarray(R_est, dtype=np.float64).reshape(-1, 3, 3)
    te = np.asarray(t_est, dtype=np.float64).reshape(-1, 3)
    B = len(Re)
    if len(te) != B:
        raise ValueError(f"R_est and t_est disagree on the batch size: {B} vs {len(te)}")
    Rg = np.asarray(R_gt, dtype=np.float64).reshape(-1, 3, 3)
    tg = np.asarray(t_gt, dtype=np.float64).reshape(-1, 3)
    if len(Rg) not in (1, B) or len(tg) != len(Rg):
        raise ValueError(f"R_gt/t_gt must be one pose or one per estimate (B={B}), got {len(Rg)}/{len(tg)}")
    Rs, ts = _syms(Rs, ts)
    return Re, te, Rg, tg, Rs, ts


def _min_sym_max_vertex(ev: _PairEval, B: int, S: int, X: np.ndarray, k0: int = 32, k1: int = 64) -> np.ndarray:
    """(B,) ``sqrt(min_s max_x sqerr)``, exact, with branch and bound over the symmetries.

    Bounds: level 0 from ``k0`` well-spread vertices for all pairs, level 1 from ``k1`` vertices
    for the pairs that survive level 0. Full evaluation in increasing bound order while a bound
    is below the best full value.
    """
    if B == 0:
        return np.zeros(0)
    V = len(X)
    if S <= 4 or V <= 2 * k0:
        b = np.repeat(np.arange(B), S)
        s = np.tile(np.arange(S), B)
        return np.sqrt(ev.max_sqerr(b, s, X).reshape(B, S).min(axis=1))

    order_pts = _fps_order_cached(X, k1)
    X0 = X[order_pts[:k0]]
    if ev.shared_gt:
        LB = ev.lower_bounds(X0)
    else:
        b_all = np.repeat(np.arange(B), S)
        s_all = np.tile(np.arange(S), B)
        LB = ev.max_sqerr(b_all, s_all, X0).reshape(B, S)
    LB[~np.isfinite(LB)] = -np.inf  # never prune on a non-finite bound

    ar = np.arange(B)
    s_first = np.argmin(LB, axis=1)
    U, arg = ev.max_sqerr(ar, s_first, X, return_arg=True)
    LB[ar, s_first] = np.inf  # done
    LB[LB >= U[:, None]] = np.inf  # pruned

    if V > 2 * k1:
        bb, ss = np.nonzero(np.isfinite(LB))
        if len(bb):
            # Well-spread vertices plus the maximisers found so far (likely maximisers of
            # neighbouring symmetries).
            sub = np.union1d(order_pts, arg)
            LB1 = ev.max_sqerr(bb, ss, X[sub])
            LB1[~np.isfinite(LB1)] = -np.inf
            LB[bb, ss] = np.where(LB1 >= U[bb], np.inf, np.maximum(LB[bb, ss], LB1))

    order = np.argsort(LB, axis=1, kind="stable")
    LB_sorted = np.take_along_axis(LB, order, axis=1)
    pos, width = 0, 2
    while pos < S:
        active = LB_sorted[:, pos] < U
        if not active.any():
            break
        bi = np.nonzero(active)[0]
        cols = np.arange(pos, min(S, pos + width))
        bb = np.repeat(bi, len(cols))
        cc = np.tile(cols, len(bi))
        keep = LB_sorted[bb, cc] < U[bb]
        bb, cc = bb[keep], cc[keep]
        if len(bb):
            np.minimum.at(U, bb, ev.max_sqerr(bb, order[bb, cc], X))
        pos += len(cols)
        width = min(2 * width, 64)
    return np.sqrt(U)


def _grouped(Re, te, Rg, tg, Rs, ts, X, K):
    """Run the kernel per distinct GT pose when there are few (shared-GT fast path)."""
    B = len(Re)
    if len(Rg) == 1:
        return _min_sym_max_vertex(_PairEval(Re, te, Rg, tg, Rs, ts, K), B, len(Rs), X)
    keys = np.concatenate([Rg.reshape(B, 9), tg], axis=1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    if len(uniq) * 8 > B:
        return _min_sym_max_vertex(_PairEval(Re, te, Rg, tg, Rs, ts, K), B, len(Rs), X)
    out = np.empty(B)
    for g in range(len(uniq)):
        m = inv == g
        i0 = int(np.argmax(m))
        ev = _PairEval(Re[m], te[m], Rg[i0:i0 + 1], tg[i0:i0 + 1], Rs, ts, K)
        out[m] = _min_sym_max_vertex(ev, int(m.sum()), len(Rs), X)
    return out


def mssd_batch(R_est, t_est, R_gt, t_gt, pts, Rs, ts, *, support_pts: np.ndarray | None = None) -> np.ndarray:
    """MSSD (mm) of B estimates: (B,) float64, equal to :func:`mssd` per estimate (~1e-12).

    R_est: (B, 3, 3); t_est: (B, 3) mm. R_gt: (3, 3) and t_gt: (3,) (one GT for all estimates,
    the fast case) or (B, 3, 3) and (B, 3) (one GT per estimate). pts: (V, 3) mm; Rs: (S, 3, 3);
    ts: (S, 3). support_pts: optional precomputed :func:`mssd_support_points` of ``pts`` (saves
    the hull computation when called repeatedly for one object).
    """
    Re, te, Rg, tg, Rs, ts = _batch_inputs(R_est, t_est, R_gt, t_gt, Rs, ts)
    X = _pts(support_pts) if support_pts is not None else mssd_support_points(pts)
    return _grouped(Re, te, Rg, tg, Rs, ts, X, None)


def mspd_batch(R_est, t_est, R_gt, t_gt, K, pts, Rs, ts) -> np.ndarray:
    """MSPD (px) of B estimates: (B,) float64, equal to :func:`mspd` per estimate (~1e-12).

    Shapes as in :func:`mssd_batch`; K (3, 3). All vertices are evaluated (the projected
    distance is not convex, so no hull reduction), with exact branch and bound over symmetries.
    """
    Re, te, Rg, tg, Rs, ts = _batch_inputs(R_est, t_est, R_gt, t_gt, Rs, ts)
    return _grouped(Re, te, Rg, tg, Rs, ts, _pts(pts), _R(K))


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
