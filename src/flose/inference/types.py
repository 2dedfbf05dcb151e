"""The typed boundary of inference: :class:`PoseRequest` in, :class:`PoseEstimate` out (units and frames in
:mod:`flose.conventions`: mm, model -> camera)."""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass, field

import numpy as np

from flose.errors import FloseInputError
from flose.types import Camera, ObjectModel

#: The stages of :meth:`flose.inference.estimator.PoseEstimator.estimate`, in order; seconds are reported per
#: object under these names.
STAGES = ("lift", "appearance", "encoder", "flow", "solver", "verify")
#: ``PoseEstimate.status`` values.
STATUSES = ("ok", "low_confidence", "failed")
#: A median depth below this (mm) means the depth map is not in millimetres (an object 2 cm from the camera).
MIN_MEDIAN_DEPTH_MM = 20.0


@dataclass
class PoseRequest:
    """One object instance to estimate.

    depth: (H, W) float **mm** (0 = missing; a BOP depth PNG times ``camera.depth_scale``, as
        :meth:`flose.io.bop.BopDataset.frame` returns it). rgb: (H, W, 3) uint8 or None (needed when the model
        uses appearance features). camera: intrinsics K (3x3, px). model: the object's mesh (mm); diameter in mm.
    mask: (H, W) bool visible-object mask, or None with ``box`` = (x, y, w, h) px: the mask is then the box's
        pixels whose depth is within half a diameter of the box's central depth (a coarse fallback).
    score: detection confidence >= 0 (multiplied into the pose score). key: an opaque id of the caller's,
        handed back in :attr:`PoseEstimate.key`.

    Construction checks the inputs and raises :class:`~flose.errors.FloseInputError` with the fix: raw uint16
    depth, depth in metres, a mask or RGB of another size than the depth, K not 3x3 or with non-positive focal
    lengths, a non-finite or non-positive diameter.
    """

    depth: np.ndarray
    camera: Camera
    model: ObjectModel
    diameter: float
    rgb: np.ndarray | None = None
    mask: np.ndarray | None = None
    box: tuple[int, int, int, int] | None = None
    score: float = 1.0
    key: Hashable | None = None

    def __post_init__(self):
        where = str(self.key) if self.key is not None else None

        def bad(problem, fix, name):
            raise FloseInputError(where, problem, fix, field=name)

        d = np.asarray(self.depth)
        if d.ndim != 2:
            bad(f"depth must be (H, W), got shape {d.shape}", "pass a single-channel depth map in mm", "depth")
        if d.dtype == np.uint16:
            bad("depth is raw uint16 (a depth PNG as read)", "multiply by the camera's depth_scale to get mm: "
                "depth_png * depth_scale", "depth")
        valid = d[np.isfinite(d) & (d > 0)]
        if valid.size and float(np.median(valid)) < MIN_MEDIAN_DEPTH_MM:
            bad(f"median depth is {float(np.median(valid)):.3g}: the depth looks like metres",
                "pass depth in millimetres (metres x 1000)", "depth")
        K = np.asarray(self.camera.K, dtype=np.float64)
        if K.shape != (3, 3):
            bad(f"K must be 3x3, got shape {K.shape}", "pass [[fx,0,cx],[0,fy,cy],[0,0,1]] in px", "camera.K")
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            bad(f"K has non-positive or non-finite focal lengths (fx {K[0, 0]}, fy {K[1, 1]})",
                "pass the camera's intrinsics in px", "camera.K")
        try:
            diameter = float(self.diameter)
        except (TypeError, ValueError):
            bad(f"diameter {self.diameter!r} is not a number", "pass the object's diameter in mm", "diameter")
        if not np.isfinite(diameter) or diameter <= 0:
            bad(f"diameter {self.diameter!r} is not a positive finite length", "pass the object's diameter in mm",
                "diameter")
        if self.mask is not None and np.shape(self.mask) != d.shape:
            bad(f"mask shape {np.shape(self.mask)} differs from depth shape {d.shape}",
                "pass a full-image mask of the depth's size", "mask")
        if self.mask is None and self.box is None:
            bad("a request needs a mask or a box", "pass mask= (H, W) bool or box=(x, y, w, h)", "mask")
        if self.rgb is not None and np.shape(self.rgb)[:2] != d.shape:
            bad(f"rgb size {np.shape(self.rgb)[:2]} differs from depth size {d.shape}", "register the depth to the RGB image",
                "rgb")
        if not np.isfinite(self.score) or float(self.score) < 0.0:
            bad(f"detection score {self.score!r} is not a finite non-negative number", "pass the detector's confidence",
                "score")


@dataclass
class PoseEstimate:
    """One estimated pose and what the pipeline saw.

    R (3,3), t (3,) mm, model -> camera. status: ``"ok"``, ``"low_confidence"`` (the depth check is below the
    config's ``low_confidence``) or ``"failed"`` (no pose; ``message`` says why; R, t are then the identity and
    zero). score: the depth check of the final pose (the fraction of the observed mask the posed model
    explains, times one minus the fraction of it in front of the observed surface;
    :func:`flose.registration.verify.depth_consistency`) times the detection score; 0 when failed. check: that
    depth check alone; appearance: the appearance agreement of the final pose (nan when not computed).
    inlier_ratio / fitness: the solver's. times: seconds per stage (:data:`STAGES`) for this object (batched stages
    split evenly), ``query_prep`` and ``total``. T_mm (N,3) the target points (camera frame), T_hat_mm (N,3) the
    flow's estimate of them in the model frame. key: the request's.
    """

    obj_id: int
    R: np.ndarray
    t: np.ndarray
    score: float
    status: str
    message: str
    inlier_ratio: float
    fitness: float
    times: dict
    T_mm: np.ndarray
    T_hat_mm: np.ndarray
    key: Hashable | None = None
    check: float = float("nan")
    appearance: float = float("nan")

    @property
    def ok(self) -> bool:
        """A pose was computed (``ok`` or ``low_confidence``)."""
        return self.status != "failed"

    def to_json(self) -> dict:
        return {"obj_id": int(self.obj_id), "status": self.status, "R": np.asarray(self.R).reshape(9).tolist(),
                "t": np.asarray(self.t).reshape(3).tolist(), "score": float(self.score), "message": self.message,
                "inlier_ratio": float(self.inlier_ratio), "fitness": float(self.fitness),
                "depth_check": None if not np.isfinite(self.check) else float(self.check),
                "appearance_check": None if not np.isfinite(self.appearance) else float(self.appearance),
                "times_s": {k: float(v) for k, v in self.times.items()}, "units": "mm, model->camera, R row-major"}

    @staticmethod
    def failed(request: PoseRequest, message: str) -> "PoseEstimate":
        return PoseEstimate(int(request.model.obj_id), np.eye(3), np.zeros(3), 0.0, "failed", message, 0.0, 0.0, {},
                            np.zeros((0, 3)), np.zeros((0, 3)), key=request.key)


@dataclass
class StageTimes:
    """Accumulates per-stage seconds over many objects (for reports)."""

    sums: dict = field(default_factory=lambda: {k: 0.0 for k in (*STAGES, "query_prep", "total")})
    n: int = 0

    def add(self, est: PoseEstimate) -> None:
        for k in self.sums:
            self.sums[k] += float(est.times.get(k, 0.0))
        self.n += 1

    def mean(self) -> dict:
        return {k: v / max(1, self.n) for k, v in self.sums.items()}
