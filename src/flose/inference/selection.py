"""Choosing one pose per object among its hypotheses, and refining the best ones (beyond the paper, which keeps
the single most-inlier pose).

The unit is a :class:`Hypothesis`: one solver result of one object, whose depth and appearance checks are
computed lazily, once. A :class:`Selector` ranks an object's hypotheses; :class:`DenseRefiner` refines the best
ones by ICP on the dense target cloud (and tries each turned by 180 degrees about the model's principal axes),
then the selector chooses again. Both are small objects behind a protocol, so a diagnostic (e.g. a ground-truth
"best of H" selector in the benchmarks) plugs in without subclassing the estimator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flose.geometry.render import ModelScene
from flose.geometry.rigid import invert
from flose.inference.types import PoseRequest
from flose.registration.icp import IcpJob, icp_batch
from flose.registration.types import ModelIndex, PoseResult, SolverParams
from flose.registration.verify import (
    APPEARANCE_WEIGHT,
    DepthObservation,
    appearance_agreement,
    depth_consistency,
    principal_axes,
    turned_poses,
)
from flose.samples import QuerySet, TargetCloud

#: Observed points (inside the mask, evenly strided) the appearance agreement averages over.
APPEARANCE_POINTS = 1024
#: Dense refinement starts near a solution, so point-to-plane ICP converges in tens of iterations; the cap
#: (``InferenceConfig.refine_iterations``) ends turned hypotheses that lead nowhere. How 50 was chosen:
#: docs/inference.md#refinement-icp-cap.
REFINE_ICP = {"icp_mode": "point_to_plane"}


@dataclass
class PreparedObject:
    """What inference needs of one mesh, built once per mesh: the dense query sample (with its appearance features),
    the ICP index, and (on first use) the ray-casting scene and the principal axes of the query points."""

    qs: QuerySet
    index: ModelIndex
    _scene: ModelScene | None = field(default=None, repr=False)
    _axes: tuple | None = field(default=None, repr=False)

    @property
    def scene(self) -> ModelScene:
        if self._scene is None:
            self._scene = ModelScene(self.qs.model)
        return self._scene

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), principal axes (3, 3)) of the query points, for turned hypotheses."""
        if self._axes is None:
            self._axes = principal_axes(self.qs.points)
        return self._axes


@dataclass
class ObjectView:
    """One object of one :meth:`~flose.inference.estimator.PoseEstimator.estimate` call: the request, its lifted
    target cloud, its prepared mesh, and the depth observation (built on first use)."""

    request: PoseRequest
    cloud: TargetCloud
    obj: PreparedObject
    index: int  # position of the request in the call (seeds the refinement's subsample)
    _depth: DepthObservation | None = field(default=None, repr=False)

    @property
    def depth(self) -> DepthObservation:
        if self._depth is None:
            self._depth = DepthObservation.of(self.request.depth, self.cloud.mask, self.request.camera.K)
        return self._depth


@dataclass
class Hypothesis:
    """One pose of one object (a solver result, or a refined one) and its checks, each computed at most once.

    pose: the solver's :class:`~flose.registration.types.PoseResult` (target -> model; ``pose.model_to_camera()``
    gives the pose). source: the flow sample it came from. T_mm, T_hat_mm: the correspondences it was solved from.
    """

    pose: PoseResult
    source: int
    T_mm: np.ndarray
    T_hat_mm: np.ndarray
    _depth_check: float | None = field(default=None, repr=False)
    _appearance: float | None = field(default=None, repr=False)

    def depth_check(self, view: ObjectView) -> float:
        """:func:`flose.registration.verify.depth_consistency` score of this pose (0 for a failed solve)."""
        if self._depth_check is None:
            if not self.pose.ok:
                self._depth_check = 0.0
            else:
                R, t = self.pose.model_to_camera()
                self._depth_check = depth_consistency(view.obj.scene, view.depth, R, t, view.request.diameter).score
        return self._depth_check

    def appearance_check(self, view: ObjectView) -> float:
        """:func:`flose.registration.verify.appearance_agreement` of this pose over the observed points inside the
        mask (0 for a failed solve or without appearance features)."""
        if self._appearance is None:
            tc, qs = view.cloud, view.obj.qs
            if not self.pose.ok or tc.features is None or qs.features is None:
                self._appearance = 0.0
            else:
                sel = np.flatnonzero(tc.inside())
                if len(sel) < 16:
                    sel = np.arange(len(tc.points))
                sel = sel[:: max(1, -(-len(sel) // APPEARANCE_POINTS))]  # evenly strided, at most APPEARANCE_POINTS
                R, t = self.pose.model_to_camera()
                self._appearance = appearance_agreement(tc.points[sel], tc.features[sel], R, t, view.obj.index.tree,
                                                        qs.features, view.request.diameter).score
        return self._appearance


class Selector(Protocol):
    """Ranks the hypotheses of one object; the estimator keeps the first one with the largest key."""

    name: str

    def keys(self, view: ObjectView, hyps: Sequence[Hypothesis]) -> list[tuple]:
        """One sort key per hypothesis (larger = better)."""
        ...


def choose(selector: Selector, view: ObjectView, hyps: Sequence[Hypothesis]) -> int:
    """Index of the hypothesis kept: the first with the largest key."""
    keys = selector.keys(view, hyps)
    return max(range(len(hyps)), key=lambda h: keys[h])


class FitnessSelector:
    """The paper's criterion: ICP fitness (ties: inlier ratio)."""

    name = "fitness"

    def keys(self, view, hyps):
        return [(h.pose.ok, h.pose.fitness, h.pose.inlier_ratio) for h in hyps]


class DepthSelector:
    """The rendered model against the observed depth (ties: fitness). Tells a pose from its flip, which fitness
    cannot."""

    name = "depth"

    def keys(self, view, hyps):
        return [(h.pose.ok, h.depth_check(view), h.pose.fitness) for h in hyps]


class DepthAppearanceSelector:
    """The depth check plus :data:`~flose.registration.verify.APPEARANCE_WEIGHT` x the appearance agreement: also
    tells apart poses that put the surface in the same place but the texture elsewhere."""

    name = "depth+appearance"

    def keys(self, view, hyps):
        return [(h.pose.ok, h.depth_check(view) + APPEARANCE_WEIGHT * h.appearance_check(view), h.pose.fitness)
                for h in hyps]


SELECTORS: dict[str, type] = {s.name: s for s in (FitnessSelector, DepthSelector, DepthAppearanceSelector)}


def make_selector(name: str) -> Selector:
    return SELECTORS[name]()


class DenseRefiner:
    """Refines the ``top`` best hypotheses of every object (and, with ``flips``, each turned by 180 degrees about
    the model's three principal axes) by one batched point-to-plane ICP of ``points`` dense mask points (how 1024
    was chosen: docs/inference.md#refinement-points), then chooses again with the selector.

    ``exit``: refine the best hypothesis (and its turns) of every object first; an object whose best refined pose
    then scores at least ``exit`` (the selector's score, the second entry of its key) keeps it, and only the
    others get the rest refined, so they choose among all of them as without ``exit`` (how the value was chosen:
    docs/speed.md#early-exit-of-the-refinement). ``merge``: ``SolverParams.icp_merge`` among an object's ICPs.
    """

    def __init__(self, top: int, flips: bool, params: SolverParams, seed: int, points: int = 1024,
                 iterations: int = 50, merge: float | None = None, exit: float | None = None):
        self.top, self.flips, self.params, self.seed = int(top), bool(flips), params, int(seed)
        self.points, self.iterations, self.merge = int(points), int(iterations), merge
        self.exit = None if exit is None else float(exit)

    def _dense_points(self, view: ObjectView) -> np.ndarray:
        tc = view.cloud
        inside = tc.inside()
        P = tc.points[inside] if inside.sum() >= 16 else tc.points
        if len(P) > self.points:
            P = P[np.random.default_rng([self.seed, view.index]).choice(len(P), self.points, replace=False)]
        return P

    def refine(self, selector: Selector, views: Sequence[ObjectView], hyps: Sequence[Sequence[Hypothesis]]) -> list[Hypothesis]:
        """One kept hypothesis per object view (``hyps[j]``: the H hypotheses of ``views[j]``)."""
        picks: list[Hypothesis | None] = [None] * len(views)
        ranked: dict[int, list[int]] = {}
        for j, (view, cand) in enumerate(zip(views, hyps)):
            keys = selector.keys(view, cand)
            top = [h for h in sorted(range(len(cand)), key=lambda h: keys[h], reverse=True)[:self.top] if cand[h].pose.ok]
            if top:
                ranked[j] = top
            else:  # nothing to refine: the solver's fallback of the first hypothesis
                picks[j] = cand[0]
        points = {j: self._dense_points(views[j]) for j in ranked}
        refined: dict[int, list[Hypothesis]] = {j: [] for j in ranked}
        rounds = [slice(0, 1), slice(1, None)] if self.exit is not None else [slice(None)]
        params = self.params.replace(**REFINE_ICP, icp_iterations=self.iterations, icp_merge=self.merge)
        for r, ranks in enumerate(rounds):
            todo = [j for j in ranked if picks[j] is None]
            members: list[tuple[int, int]] = []  # (object j, hypothesis h) of each job
            jobs: list[IcpJob] = []
            for j in todo:
                for h in ranked[j][ranks]:
                    R, t = hyps[j][h].pose.model_to_camera()
                    for Rs, ts in [(R, t)] + (turned_poses(R, t, *views[j].obj.axes) if self.flips else []):
                        members.append((j, h))
                        jobs.append(IcpJob(points[j], views[j].obj.index, *invert(Rs, ts), group=j))
            for (j, h), o in zip(members, icp_batch(jobs, params) if jobs else []):
                refined[j].append(self._refined(views[j], hyps[j][h], h, o))
            for j in todo:
                k = choose(selector, views[j], refined[j])
                if r == len(rounds) - 1 or selector.keys(views[j], refined[j][k:k + 1])[0][1] >= self.exit:
                    picks[j] = refined[j][k]
        return picks

    def _refined(self, view: ObjectView, src: Hypothesis, h: int, o) -> Hypothesis:
        """The hypothesis of the refinement ICP output ``o`` started from ``src`` (hypothesis ``h`` of the object)."""
        res = np.linalg.norm(src.T_mm @ o.R.T + o.t - src.T_hat_mm, axis=1) < self.params.ransac_threshold(view.request.diameter)
        p = src.pose
        return Hypothesis(
            PoseResult(o.R, o.t, float(res.mean()), int(res.sum()), o.fitness, o.rmse,
                       iterations={**p.iterations, "refine_icp": o.iterations}, seconds=p.seconds,
                       method=p.method + "+refine", ok=p.ok, message=p.message, inliers=res,
                       info={**p.info, "refined_from": h}),
            source=h, T_mm=src.T_mm, T_hat_mm=src.T_hat_mm)
