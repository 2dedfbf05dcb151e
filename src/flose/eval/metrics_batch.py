"""Exact batched MSSD and MSPD: many estimates against one GT, the numbers of :func:`flose.eval.metrics.mssd` /
:func:`flose.eval.metrics.mspd` (up to float rounding, ~1e-12), much faster. Conventions and units: those of
:mod:`flose.eval.metrics`.

Two exact accelerations:

* MSSD: ``|A x + b|`` is convex in ``x``, so its maximum over the vertices is attained at a
  vertex of their convex hull; only hull vertices are evaluated (:func:`mssd_support_points`).
* Both: branch and bound over the symmetries. The maximum over a vertex subset is a lower bound
  of the maximum over all vertices; a symmetry whose bound is not below the best full value so
  far cannot be the minimiser and is skipped. Symmetries are visited in increasing bound order.
"""

from __future__ import annotations

import numpy as np

from flose.eval.metrics import _CHUNK_ELEMS, _R, _pts, _syms

__all__ = ["mssd_batch", "mspd_batch", "mssd_support_points"]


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
