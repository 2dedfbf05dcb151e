"""Vectorised ICP of the target points T against the model points Q (numpy + scipy cKDTree).

Neighbours are re-queried only for target points whose nearest model point may have changed since their
last query (exact bound by the triangle inequality, see :class:`_BatchNeighbours`). Many problems (the
hypotheses of every object of an image) run at once (:func:`icp_batch`): each follows its own rules, the
KD-tree queries of problems on the same model are one call per iteration, the updates one batched SVD.

The pose maps target -> model (``x_model ~ R T + t``), units of the inputs. The KD-tree is built once on Q
(:class:`flose.registration.types.ModelIndex`, cache it per object). Each iteration: one batched nearest-neighbour
query of all transformed target points (``distance_upper_bound`` = the maximum correspondence distance), then

* ``point_to_point``: Kabsch on the matched pairs (batched 3x3 SVD with the determinant correction), as
  Open3D's default;
* ``point_to_plane``: one Gauss-Newton step of ``sum_i ((R p_i + t - q_i) . n_i)^2`` (linearised rotation about
  the centroid, 6x6 normal equations with a tiny damping, exact rotation from the axis-angle update).

Fitness and RMSE follow Open3D: ``fitness`` = matched target points / all target points, ``rmse`` = RMS distance
of the matched pairs. It stops when both change by less than ``icp_relative_fitness`` / ``icp_relative_rmse``
of their previous values (with an absolute floor of 1e-9 x the target's RMS radius for the RMSE, so exact data
converges; Open3D compares absolute changes with thresholds it calls relative), when the matches repeat a set
seen at an earlier iteration (a cycle of period >= 2, frequent with point-to-plane, where Open3D runs on to its
iteration limit; the best pose of the cycle, most matches then lowest RMSE, is kept), or when fewer than 3
target points are matched.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from flose.registration.types import ModelIndex, SolverParams, _to_numpy


@dataclass
class IcpOutput:
    """R (3,3), t (3,): refined target -> model map; fitness, rmse at that pose; iterations run; converged:
    the relative-change criterion was met (False: iteration limit or too few matches); seconds: wall time;
    queried: nearest-neighbour queries made (see ``icp_reuse_neighbours``)."""

    R: np.ndarray
    t: np.ndarray
    fitness: float
    rmse: float
    iterations: int
    converged: bool
    seconds: float
    message: str = ""
    queried: int = 0  # KD-tree point queries made (N per iteration without neighbour reuse)


def evaluate(T: np.ndarray, model: ModelIndex, R: np.ndarray, t: np.ndarray, max_distance: float,
             workers: int = 1) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Open3D-style fitness and inlier RMSE of ``R T + t`` against the model points.

    Returns ``(fitness, rmse, dist (N,), idx (N,))``; dist is inf and idx = M where no model point lies within
    ``max_distance``.
    """
    X = T @ R.T + t
    d, j = model.tree.query(X, k=1, distance_upper_bound=max_distance, workers=workers)
    return (*_fit_rmse(d, len(T)), d, j)


def _fit_rmse(d: np.ndarray, n: int) -> tuple[float, float]:
    ok = np.isfinite(d)
    m = int(ok.sum())
    if m == 0:
        return 0.0, 0.0
    return m / max(n, 1), float(np.sqrt(np.mean(d[ok] ** 2)))


def icp(T, Q, R0: np.ndarray, t0: np.ndarray, params: SolverParams = SolverParams(), *,
        max_distance: float | None = None, Q_normals: np.ndarray | None = None) -> IcpOutput:
    """Refine the target -> model map ``(R0, t0)`` by ICP of T (N,3) against the model points Q.

    Q: (M,3) array or a :class:`ModelIndex` (reuses its KD-tree and normals). ``max_distance`` defaults to
    ``params.icp_max_distance`` (input units); ``params.icp_mode`` picks point-to-point or point-to-plane.
    One problem of :func:`icp_batch` (the same code path, so single and batched results agree).
    """
    return icp_batch([IcpJob(T, ModelIndex.of(Q, Q_normals), R0, t0, max_distance)], params)[0]


@dataclass
class IcpJob:
    """One ICP problem of :func:`icp_batch`: target points T (N,3), the model (a :class:`ModelIndex`; jobs that
    share one index share its KD-tree queries), the initial target -> model map, and the maximum correspondence
    distance (None: ``params.icp_max_distance``), all in the inputs' length unit."""

    T: object
    model: ModelIndex
    R0: np.ndarray
    t0: np.ndarray
    max_distance: float | None = None


def icp_batch(jobs: list[IcpJob], params: SolverParams = SolverParams()) -> list[IcpOutput]:
    """ICP of many problems at once (e.g. the H hypotheses of every object of an image).

    Each problem follows exactly the rules of :func:`icp` (its own convergence test, cycle detection and
    iteration count); what is shared is the work: one KD-tree query per model and iteration for the target
    points of all its problems that need one, and one batched 3x3 SVD (or 6x6 solve) for every problem's
    update. The per-iteration cost of a problem falls from ~0.9 ms (a query call, a Kabsch and the bookkeeping
    on their own) to a fraction of it. ``seconds`` of each output is the batch time divided by the problems.
    """
    t_start = time.perf_counter()
    B = len(jobs)
    if B == 0:
        return []
    plane = params.icp_mode == "point_to_plane"
    Ps = [np.ascontiguousarray(_to_numpy(j.T)) for j in jobs]
    ns = np.array([len(p) for p in Ps])
    Nm = max(1, int(ns.max()))
    P = np.zeros((B, Nm, 3))
    valid = np.zeros((B, Nm), dtype=bool)
    for b, p in enumerate(Ps):
        P[b, :len(p)] = p
        valid[b, :len(p)] = True
    R = np.stack([np.asarray(j.R0, dtype=np.float64).reshape(3, 3) for j in jobs])
    t = np.stack([np.asarray(j.t0, dtype=np.float64).reshape(3) for j in jobs])
    dmax = np.array([float(params.icp_max_distance if j.max_distance is None else j.max_distance) for j in jobs])
    # absolute floor of the relative tests (exact data: rmse ~ 1e-13 fluctuates by 100 %)
    floor = np.array([1e-9 * float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()) + 1e-300) if len(p) else 0.0
                      for p in Ps])
    groups: dict[tuple, list[int]] = {}
    for b, j in enumerate(jobs):
        groups.setdefault((id(j.model), dmax[b]), []).append(b)
    nn = _BatchNeighbours(jobs, groups, dmax, params.icp_workers, params.icp_reuse_neighbours, valid)
    X = P @ np.transpose(R, (0, 2, 1)) + t[:, None, :]
    nn.start(X)
    d, jj = nn.matches()
    fit, rmse = _fit_rmse_b(d, ns)
    out: list[IcpOutput | None] = [None] * B
    active = np.ones(B, dtype=bool)
    iters = np.zeros(B, dtype=int)
    msg = [""] * B
    last_key = [None] * B
    seen: list[dict] = [dict() for _ in range(B)]
    poses: list[list] = [[] for _ in range(B)]
    for b in range(B):
        if ns[b] < 3:
            out[b] = IcpOutput(R[b].copy(), t[b].copy(), 0.0, 0.0, 0, False, 0.0, f"need >= 3 points, got {ns[b]}")
            active[b] = False
            continue
        last_key[b] = np.where(np.isfinite(d[b, :ns[b]]), jj[b, :ns[b]], -1).tobytes()
        seen[b][last_key[b]] = 0
        poses[b].append((fit[b], rmse[b], R[b].copy(), t[b].copy()))

    def finish(b, converged):
        out[b] = IcpOutput(R[b].copy(), t[b].copy(), float(fit[b]), float(rmse[b]), int(iters[b]), converged, 0.0,
                           msg[b], int(nn.queried[b]))
        active[b] = False

    for it in range(1, int(params.icp_iterations) + 1):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        ok = np.isfinite(d[idx])
        cnt = ok.sum(1)
        few = cnt < 3
        for k in np.nonzero(few)[0]:
            b = idx[k]
            msg[b] = "fewer than 3 target points within the ICP distance"
            finish(b, False)
        if few.any():
            idx, ok = idx[~few], ok[~few]
            if len(idx) == 0:
                break
        src = X[idx]
        w = ok.astype(np.float64)[..., None]
        dst = nn.gather(idx, "points") * w  # unmatched rows read some model point; w masks them
        if plane:
            dR, dt = _point_to_plane_steps(src, dst, nn.gather(idx, "normals") * w, w)
        else:
            dR, dt = _kabsch_steps(src, dst, w)
        R[idx] = dR @ R[idx]
        t[idx] = np.einsum("bij,bj->bi", dR, t[idx]) + dt
        X[idx] = P[idx] @ np.transpose(R[idx], (0, 2, 1)) + t[idx][:, None, :]
        nn.move(X, idx)
        d_new, j_new = nn.matches(idx)
        d[idx], jj[idx] = d_new, j_new
        fit_new, rmse_new = _fit_rmse_b(d_new, ns[idx])
        done = ((np.abs(fit_new - fit[idx]) <= params.icp_relative_fitness * np.maximum(fit[idx], 1e-12))
                & (np.abs(rmse_new - rmse[idx]) <= np.maximum(params.icp_relative_rmse * rmse[idx], floor[idx])))
        for k, b in enumerate(idx):
            iters[b] = it
            fb, rb = float(fit_new[k]), float(rmse_new[k])
            poses[b].append((fb, rb, R[b].copy(), t[b].copy()))
            n = ns[b]
            key = np.where(np.isfinite(d[b, :n]), jj[b, :n], -1).tobytes()
            if key == last_key[b]:  # same matches as the previous iteration: no cycle
                seen[b][key] = it
                first = it
            else:
                first = seen[b].setdefault(key, it)
            last_key[b] = key
            stop = bool(done[k])
            if not stop and first < it:
                # the matches cycle (period it - first; typical of point-to-plane): keep the best pose of the cycle
                stop, msg[b] = True, f"stopped on a {it - first}-cycle of the matches"
                fb, rb, Rb, tb = max(poses[b][first + 1:], key=lambda q: (q[0], -q[1]))
                R[b], t[b] = Rb, tb
            fit[b], rmse[b] = fb, rb
            if stop:
                finish(b, True)
    for b in np.nonzero(active)[0]:  # iteration limit
        finish(b, False)
    per = (time.perf_counter() - t_start) / B
    for o in out:
        o.seconds = per
    return out


def _fit_rmse_b(d: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched :func:`_fit_rmse`: d (B, Nm) distances (inf = unmatched or padding), n (B,) target sizes."""
    ok = np.isfinite(d)
    m = ok.sum(1)
    sq = np.where(ok, d, 0.0) ** 2
    rmse = np.sqrt(sq.sum(1) / np.maximum(m, 1))
    return np.where(m > 0, m / np.maximum(n, 1), 0.0), np.where(m > 0, rmse, 0.0)


def _kabsch_steps(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched Kabsch on the matched pairs: src, dst (B, Nm, 3), w (B, Nm, 1) 0/1 -> dR (B,3,3), dt (B,3)."""
    n = w.sum(1)
    cs = (w * src).sum(1) / n
    cd = (w * dst).sum(1) / n
    H = np.einsum("bni,bnj->bij", (src - cs[:, None]) * w, dst - cd[:, None])
    U, _, Vt = np.linalg.svd(H)
    s = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    V = np.transpose(Vt, (0, 2, 1)).copy()
    V[:, :, 2] *= s[:, None]
    dR = V @ np.transpose(U, (0, 2, 1))
    return dR, cd - np.einsum("bij,bj->bi", dR, cs)


def _point_to_plane_steps(src: np.ndarray, dst: np.ndarray, nrm: np.ndarray, w: np.ndarray):
    """One Gauss-Newton step of point-to-plane ICP per problem: the increment (dR, dt) with ``src' = dR src + dt``
    minimising ``sum_i w_i ((src_i - dst_i) . n_i)^2`` linearised about the centroid (6x6 normal equations with a
    tiny damping, exact rotation from the axis-angle update). src, dst, nrm (B, Nm, 3), w (B, Nm, 1) 0/1."""
    n = w.sum(1)
    c = (w * src).sum(1) / n
    p = src - c[:, None]
    r = ((src - dst) * nrm).sum(2, keepdims=True) * w
    J = np.concatenate([np.cross(p, nrm), nrm], axis=2) * w  # (B, Nm, 6)
    A = np.einsum("bni,bnj->bij", J, J)
    g = np.einsum("bni,bn->bi", J, r[..., 0])
    tr = np.trace(A, axis1=1, axis2=2)
    A = A + (1e-9 * np.maximum(tr, 1e-12))[:, None, None] * np.eye(6)
    try:
        x = -np.linalg.solve(A, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        x = np.stack([-np.linalg.lstsq(a, v, rcond=None)[0] for a, v in zip(A, g)])
    wv, tau = x[:, :3], x[:, 3:]
    ang = np.linalg.norm(wv, axis=1)
    a = wv / np.where(ang > 1e-15, ang, 1.0)[:, None]
    Kx = np.zeros((len(a), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    dR = np.eye(3) + np.sin(ang)[:, None, None] * Kx + (1 - np.cos(ang))[:, None, None] * (Kx @ Kx)
    dR[ang <= 1e-15] = np.eye(3)
    # rotate about the centroid: src' = dR (src - c) + c + tau
    return dR, c + tau - np.einsum("bij,bj->bi", dR, c)


class _BatchNeighbours:
    """Exact nearest model point of every (moving) target point of many problems, re-queried only where it may
    have changed; one KD query per (model, distance) group and iteration.

    With ``reuse``, each KD query asks for the 2 nearest points within ``2 * dmax``; a point keeps its nearest
    neighbour ``j`` as long as its accumulated displacement stays below the margin ``(d2 - d1) / 2`` (triangle
    inequality: no other model point can have become closer; ``d2 = 2 dmax`` when the query found no second
    point), and a point with no model point within ``2 dmax`` stays unmatched until it has moved by ``dmax``.
    Distances of kept matches are recomputed exactly, so the matches are those of a full query (ties aside),
    at a fraction of the cost once ICP moves by less than the sample spacing. Without ``reuse``: one full
    query (k=1, within dmax) per iteration.
    """

    def __init__(self, jobs, groups: dict, dmax: np.ndarray, workers: int, reuse: bool, valid: np.ndarray):
        self.jobs, self.dmax, self.workers, self.reuse, self.valid = jobs, dmax, workers, reuse, valid
        B, Nm = valid.shape
        self.group_of = np.zeros(B, dtype=int)
        self.groups = []
        for g, (key, members) in enumerate(groups.items()):
            self.groups.append((jobs[members[0]].model, float(key[1])))
            self.group_of[members] = g
        self.j = np.full((B, Nm), -1, dtype=np.int64)
        self.margin = np.zeros((B, Nm))
        self.acc = np.zeros((B, Nm))
        self.queried = np.zeros(B, dtype=np.int64)
        self.X = None

    def start(self, X: np.ndarray) -> None:
        self.X = X.copy()
        self._query(self.valid.copy())

    def _query(self, sel: np.ndarray) -> None:
        """Query the points of the (B, Nm) mask ``sel``, one KD call per group."""
        self.queried += sel.sum(1)
        one = len(self.groups) == 1
        for g, (model, dm) in enumerate(self.groups):
            bi, ni = np.nonzero(sel if one else sel & (self.group_of == g)[:, None])
            if len(bi) == 0:
                continue
            pts = self.X[bi, ni]
            if not self.reuse:
                d, j = model.tree.query(pts, k=1, distance_upper_bound=dm, workers=self.workers)
                self.j[bi, ni] = np.where(np.isfinite(d), j, -1)
                continue
            ub = 2.0 * dm
            d, j = model.tree.query(pts, k=2, distance_upper_bound=ub, workers=self.workers)
            d1, d2 = d[:, 0], d[:, 1]
            found = np.isfinite(d1)
            self.j[bi, ni] = np.where(found, j[:, 0], -1)
            with np.errstate(invalid="ignore"):
                mg = np.where(np.isfinite(d2), 0.5 * (d2 - d1), 0.5 * (ub - d1))
            self.margin[bi, ni] = np.where(found, mg, dm)
            self.acc[bi, ni] = 0.0

    def move(self, X: np.ndarray, idx: np.ndarray) -> None:
        """The problems ``idx`` moved to ``X[idx]``."""
        sel = np.zeros(self.valid.shape, dtype=bool)
        if not self.reuse:
            self.X[idx] = X[idx]
            sel[idx] = self.valid[idx]
            self._query(sel)
            return
        self.acc[idx] += np.sqrt(((X[idx] - self.X[idx]) ** 2).sum(2))
        self.X[idx] = X[idx]
        sel[idx] = (self.acc[idx] >= self.margin[idx]) & self.valid[idx]
        if sel.any():
            self._query(sel)

    def _members(self, idx: np.ndarray):
        """(group, positions k in idx, problems idx[k]) for each group with problems in ``idx``."""
        if len(self.groups) == 1:
            yield 0, slice(None), idx
            return
        g_of = self.group_of[idx]
        for g in np.unique(g_of):
            k = np.nonzero(g_of == g)[0]
            yield g, k, idx[k]

    def gather(self, idx: np.ndarray, what: str) -> np.ndarray:
        """Model ``points`` or ``normals`` at the current match of every point of the problems idx,
        (len(idx), Nm, 3); rows without a match (j = -1) read the last model point (mask them)."""
        out = np.empty((len(idx), self.j.shape[1], 3))
        for g, k, b in self._members(idx):
            model = self.groups[g][0]
            out[k] = getattr(model, what)[self.j[b]]
        return out

    def matches(self, idx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(dist, idx) for the problems ``idx`` (all: None), each (len(idx), Nm): exact distance to the nearest
        model point, inf where it is >= dmax, unmatched or padding."""
        idx = np.arange(len(self.j)) if idx is None else idx
        j = self.j[idx]
        diff = self.X[idx] - self.gather(idx, "points")
        d = np.sqrt(np.einsum("bij,bij->bi", diff, diff))
        d[(d >= self.dmax[idx][:, None]) | (j < 0) | ~self.valid[idx]] = np.inf
        return d, j


