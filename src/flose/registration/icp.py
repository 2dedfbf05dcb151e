"""Vectorised ICP of the target points T against the model points Q (numpy + scipy cKDTree).

Neighbours are re-queried only for target points whose nearest model point may have changed since their
last query (exact bound by the triangle inequality, see :class:`_Batch`). Many problems (the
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

from flose.registration.icp_steps import kabsch_steps, point_to_plane_steps, pose_gap2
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
    distance (None: ``params.icp_max_distance``), all in the inputs' length unit. ``group``: the problems
    ``SolverParams.icp_merge`` compares with each other (None: never merged)."""

    T: object
    model: ModelIndex
    R0: np.ndarray
    t0: np.ndarray
    max_distance: float | None = None
    group: int | None = None


def icp_batch(jobs: list[IcpJob], params: SolverParams = SolverParams()) -> list[IcpOutput]:
    """ICP of many problems at once (e.g. the H hypotheses of every object of an image).

    Each problem follows exactly the rules of :func:`icp` (its own convergence test, cycle detection and
    iteration count); what is shared is the work: one KD-tree query per model and iteration for the target
    points of all its problems that need one, and one batched 3x3 SVD (or 6x6 solve) for every problem's
    update. The arrays hold the running problems only (a problem that stops is dropped from them), so an
    iteration costs a fixed number of numpy calls however many problems run. ``seconds`` of each output is the
    batch time divided by the problems. With ``params.icp_merge``, a problem that reaches the pose of another of
    its group returns that one's result (its ``message`` says which).
    """
    t_start = time.perf_counter()
    B = len(jobs)
    if B == 0:
        return []
    plane = params.icp_mode == "point_to_plane"
    out: list[IcpOutput | None] = [None] * B
    Ps = [np.ascontiguousarray(_to_numpy(j.T)) for j in jobs]
    R0 = [np.asarray(j.R0, dtype=np.float64).reshape(3, 3).copy() for j in jobs]
    t0 = [np.asarray(j.t0, dtype=np.float64).reshape(3).copy() for j in jobs]
    run = []
    for b, p in enumerate(Ps):
        if len(p) < 3:
            out[b] = IcpOutput(R0[b], t0[b], 0.0, 0.0, 0, False, 0.0, f"need >= 3 points, got {len(p)}")
        else:
            run.append(b)
    if run:
        st = _Batch([jobs[b] for b in run], [Ps[b] for b in run], [R0[b] for b in run], [t0[b] for b in run], params)
        for b, o in zip(run, st.solve(plane)):
            out[b] = o
    per = (time.perf_counter() - t_start) / B
    for o in out:
        o.seconds = per
    return out


#: model points returned per KD query when neighbours are reused (see :class:`_Batch`; 8 or 16 were slower:
#: docs/speed.md#accurate-preset-at-1-s)
CANDIDATES = 4


class _Batch:
    """The running ICP problems of :func:`icp_batch`, stacked: row k of every array is problem ``ids[k]``.

    Nearest neighbours: exact nearest model point of every (moving) target point, re-queried only where it may
    have changed. With ``icp_reuse_neighbours``, a KD query returns the ``CANDIDATES`` nearest model points
    within ``2 dmax`` of the point's position x0 and the distance ``b`` of the farthest of them (``2 dmax`` when
    fewer were found). Once the point has moved by ``delta`` from x0, every other model point is at least
    ``b - delta`` away (triangle inequality), so the nearest candidate is the exact nearest neighbour whenever
    its distance is ``<= b - delta`` (and "no model point within dmax" is exact when the nearest candidate is
    ``>= dmax`` and ``b - delta >= dmax``); only the points where neither holds are queried again. Distances are
    recomputed from the model points every iteration, so the matches are those of a full query (ties aside).
    Without reuse: one full query (k=1, within dmax) per iteration. Queries of the problems that share a model
    (and distance) are one KD call.
    """

    def __init__(self, jobs, Ps, R0, t0, params: SolverParams):
        self.params = params
        B = len(jobs)
        self.ns = np.array([len(p) for p in Ps])
        Nm = int(self.ns.max())
        self.P = np.zeros((B, Nm, 3))
        self.valid = np.zeros((B, Nm), dtype=bool)
        for k, p in enumerate(Ps):
            self.P[k, :len(p)] = p
            self.valid[k, :len(p)] = True
        self.R, self.t = np.stack(R0), np.stack(t0)
        self.dmax = np.array([float(params.icp_max_distance if j.max_distance is None else j.max_distance) for j in jobs])
        # absolute floor of the relative tests (exact data: rmse ~ 1e-13 fluctuates by 100 %)
        self.floor = np.array([1e-9 * float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()) + 1e-300) for p in Ps])
        keys: dict[tuple, int] = {}
        self.models = []
        gid = []
        for k, j in enumerate(jobs):
            key = (id(j.model), self.dmax[k])
            if key not in keys:
                keys[key] = len(self.models)
                self.models.append((j.model, self.dmax[k]))
            gid.append(keys[key])
        self.gid = np.array(gid)
        self.grp = np.array([-1 if j.group is None else int(j.group) for j in jobs])
        # moments of each problem's points, for icp_merge's pose gap (zeros when it is off)
        merge = params.icp_merge is not None
        self.mu = np.stack([p.mean(0) if merge else np.zeros(3) for p in Ps])
        self.M2 = np.stack([p.T @ p / len(p) if merge else np.zeros((3, 3)) for p in Ps])
        self.ids = np.arange(B)
        self.j = np.full((B, Nm), -1, dtype=np.int64)
        kc = CANDIDATES if params.icp_reuse_neighbours else 1
        self.cand = np.full((B, Nm, kc), -1, dtype=np.int64)
        self.bound = np.zeros((B, Nm))
        self.x0 = np.zeros((B, Nm, 3))  # position of each point at its last KD query
        self.queried = np.zeros(B, dtype=np.int64)
        self._rows()

    def _rows(self) -> None:
        """Rows of each model group (after the problems changed)."""
        self.rows = [(g, np.nonzero(self.gid == g)[0]) for g in np.unique(self.gid)]
        if len(self.rows) == 1:
            self.rows = [(self.rows[0][0], slice(None))]

    def _keep(self, keep: np.ndarray) -> None:
        """Drop the rows of the problems that stopped."""
        for name in ("ns", "P", "valid", "R", "t", "dmax", "floor", "gid", "ids", "j", "cand", "bound", "x0", "X", "d",
                     "Y", "fit", "rmse", "queried", "grp", "mu", "M2"):
            setattr(self, name, getattr(self, name)[keep])
        self._rows()

    def _query(self, sel: np.ndarray) -> None:
        """KD queries of the points in the (B, Nm) mask ``sel``: their match ``j`` (and, with reuse, their
        candidates and bound), one call per model group."""
        reuse = self.params.icp_reuse_neighbours
        for g, rows in self.rows:
            model, dm = self.models[g]
            bi, ni = np.nonzero(sel[rows])
            if len(bi) == 0:
                continue
            if not isinstance(rows, slice):
                bi = rows[bi]
            pts = self.X[bi, ni]
            if not reuse:
                d, jj = model.tree.query(pts, k=1, distance_upper_bound=dm, workers=self.params.icp_workers)
                self.j[bi, ni] = np.where(np.isfinite(d), jj, -1)
                continue
            ub = 2.0 * dm
            d, jj = model.tree.query(pts, k=CANDIDATES, distance_upper_bound=ub, workers=self.params.icp_workers)
            found = np.isfinite(d)
            self.cand[bi, ni] = np.where(found, jj, -1)
            self.bound[bi, ni] = np.where(found[:, -1], d[:, -1], ub)
            self.x0[bi, ni] = pts
            self.j[bi, ni] = np.where(found[:, 0], jj[:, 0], -1)

    def _from_candidates(self) -> np.ndarray:
        """Set ``j`` to the nearest candidate wherever that is provably the nearest model point; returns the
        (B, Nm) mask of the points that need a new KD query."""
        C = self.cand
        Yc = np.empty(C.shape + (3,))
        for g, rows in self.rows:
            Yc[rows] = self.models[g][0].points[C[rows]]  # -1 reads the last point: masked below
        diff = Yc - self.X[:, :, None, :]
        dc2 = np.einsum("bnki,bnki->bnk", diff, diff)
        dc2[C < 0] = np.inf
        B, N, k = C.shape
        flat = np.arange(B * N)
        a = dc2.reshape(-1, k).argmin(1)
        m = np.sqrt(dc2.reshape(-1, k)[flat, a]).reshape(B, N)
        jn = C.reshape(-1, k)[flat, a].reshape(B, N)
        moved = self.X - self.x0
        slack = self.bound - np.sqrt(np.einsum("bni,bni->bn", moved, moved))
        dm = self.dmax[:, None]
        exact = (m <= slack) | ((m >= dm) & (slack >= dm))
        self.j = np.where(exact, jn, self.j)  # jn = -1 where no candidate exists
        return ~exact & self.valid

    def _match(self) -> None:
        """Y: the matched model point of every target point (rows without a match read some model point);
        d: exact distances, inf where >= dmax, unmatched or padding; fit / rmse per problem (Open3D's)."""
        self.Y = np.empty_like(self.X)
        for g, rows in self.rows:
            self.Y[rows] = self.models[g][0].points[self.j[rows]]
        diff = self.X - self.Y
        d = np.sqrt(np.einsum("bij,bij->bi", diff, diff))
        d[(d >= self.dmax[:, None]) | (self.j < 0) | ~self.valid] = np.inf
        self.d = d
        ok = np.isfinite(d)
        m = ok.sum(1)
        rmse = np.sqrt((np.where(ok, d, 0.0) ** 2).sum(1) / np.maximum(m, 1))
        self.fit = np.where(m > 0, m / np.maximum(self.ns, 1), 0.0)
        self.rmse = np.where(m > 0, rmse, 0.0)

    def _transform(self) -> None:
        self.X = self.P @ np.transpose(self.R, (0, 2, 1)) + self.t[:, None, :]

    def solve(self, plane: bool) -> list[IcpOutput]:
        params = self.params
        B0 = len(self.ids)
        res: list[IcpOutput | None] = [None] * B0
        reuse = params.icp_reuse_neighbours
        self._transform()
        self._query(self.valid)
        self.queried += self.valid.sum(1)
        self._match()
        iters = np.zeros(B0, dtype=int)
        msg = [""] * B0
        seen: list[dict] = [dict() for _ in range(B0)]
        last_key = [b""] * B0
        poses: list[list] = [[] for _ in range(B0)]
        alias: dict[int, int] = {}  # problem -> the problem whose result it returns (icp_merge)
        grp0 = self.grp.copy()
        for k, b in enumerate(self.ids):
            n = self.ns[k]
            last_key[b] = np.where(np.isfinite(self.d[k, :n]), self.j[k, :n], -1).tobytes()
            seen[b][last_key[b]] = 0
            poses[b].append((self.fit[k], self.rmse[k], self.R[k].copy(), self.t[k].copy()))

        def finish(k, converged):
            b = self.ids[k]
            res[b] = IcpOutput(self.R[k].copy(), self.t[k].copy(), float(self.fit[k]), float(self.rmse[k]),
                               int(iters[b]), converged, 0.0, msg[b], int(self.queried[k]))

        for it in range(1, int(params.icp_iterations) + 1):
            ok = np.isfinite(self.d)
            few = ok.sum(1) < 3
            if few.any():
                for k in np.nonzero(few)[0]:
                    msg[self.ids[k]] = "fewer than 3 target points within the ICP distance"
                    finish(k, False)
                self._keep(~few)
                if len(self.ids) == 0:
                    break
                ok = ok[~few]
            w = ok.astype(np.float64)[..., None]
            dst = self.Y * w
            if plane:
                nrm = np.empty_like(self.X)
                for g, rows in self.rows:
                    nrm[rows] = self.models[g][0].normals[self.j[rows]]
                dR, dt = point_to_plane_steps(self.X, dst, nrm * w, w)
            else:
                dR, dt = kabsch_steps(self.X, dst, w)
            self.R = dR @ self.R
            self.t = np.einsum("bij,bj->bi", dR, self.t) + dt
            fit, rmse = self.fit, self.rmse
            self._transform()
            if reuse:
                sel = self._from_candidates()
            else:
                sel = self.valid
            if sel.any():
                self._query(sel)
                self.queried += sel.sum(1)
            self._match()
            done = ((np.abs(self.fit - fit) <= params.icp_relative_fitness * np.maximum(fit, 1e-12))
                    & (np.abs(self.rmse - rmse) <= np.maximum(params.icp_relative_rmse * rmse, self.floor)))
            stop = np.zeros(len(self.ids), dtype=bool)
            for k, b in enumerate(self.ids):
                iters[b] = it
                fb, rb = float(self.fit[k]), float(self.rmse[k])
                poses[b].append((fb, rb, self.R[k].copy(), self.t[k].copy()))
                n = self.ns[k]
                key = np.where(np.isfinite(self.d[k, :n]), self.j[k, :n], -1).tobytes()
                if key == last_key[b]:  # same matches as the previous iteration: no cycle
                    seen[b][key] = it
                    first = it
                else:
                    first = seen[b].setdefault(key, it)
                last_key[b] = key
                stop[k] = bool(done[k])
                if not stop[k] and first < it:
                    # the matches cycle (period it - first; typical of point-to-plane): keep the best pose of the cycle
                    stop[k], msg[b] = True, f"stopped on a {it - first}-cycle of the matches"
                    fb, rb, Rb, tb = max(poses[b][first + 1:], key=lambda q: (q[0], -q[1]))
                    self.R[k], self.t[k], self.fit[k], self.rmse[k] = Rb, tb, fb, rb
                if stop[k]:
                    finish(k, True)
            if params.icp_merge is not None:
                for k in np.nonzero(self._merged(stop, res, grp0, alias, msg))[0]:
                    stop[k] = True
                    finish(k, False)
            if stop.any():
                self._keep(~stop)
                if len(self.ids) == 0:
                    break
        for k in range(len(self.ids)):  # iteration limit
            finish(k, False)
        for b, a in alias.items():
            while a in alias:
                a = alias[a]
            o = res[a]
            res[b] = IcpOutput(o.R.copy(), o.t.copy(), o.fitness, o.rmse, res[b].iterations, o.converged, 0.0,
                               f"{msg[b]}; returns problem {a}'s result", res[b].queried)
        return res

    def _merged(self, stop, res, grp0, alias, msg) -> np.ndarray:
        """Running rows (not in ``stop``) at the pose of an earlier or stopped problem of their group (``icp_merge``);
        records their ``alias`` and ``msg``."""
        end = np.zeros(len(self.ids), dtype=bool)
        for g in np.unique(self.grp[~stop]):
            if g < 0:
                continue
            rows = np.nonzero((self.grp == g) & ~stop)[0]  # batch order = problem order
            done = [b for b, o in enumerate(res) if o is not None and grp0[b] == g and b not in alias]
            ref_ids = np.array(done + [int(self.ids[q]) for q in rows])
            R = np.stack([res[b].R for b in done] + list(self.R[rows]))
            t = np.stack([res[b].t for b in done] + list(self.t[rows]))
            gap2 = pose_gap2(self.R[rows][:, None], self.t[rows][:, None], R[None], t[None], self.mu[rows][:, None],
                             self.M2[rows][:, None])
            eligible = (np.arange(len(ref_ids)) < len(done))[None] | (ref_ids[None] < self.ids[rows][:, None])
            near = eligible & (gap2 < ((self.params.icp_merge * self.dmax[rows]) ** 2)[:, None])
            for i in np.nonzero(near.any(1))[0]:
                b = int(self.ids[rows[i]])
                alias[b] = int(ref_ids[np.nonzero(near[i])[0][0]])
                msg[b] = f"stopped: the pose of problem {alias[b]}"
                end[rows[i]] = True
        return end
