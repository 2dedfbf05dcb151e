"""Parameters, results and the model index shared by every pose solver (the paper, Sec. 3, the last step).

Direction and units
    Every solver estimates the rigid map **target -> model**: ``T_hat ~ R @ T + t`` where ``T`` (N,3) are the
    observed points (camera frame) and ``T_hat`` (N,3) the flow model's estimate of them in the model frame
    (correspondences ``T[i] <-> T_hat[i]``). ICP refines it against the model points ``Q`` (M,3), model frame.
    The caller inverts the result for the model -> camera pose (:meth:`PoseResult.model_to_camera`).

    The solvers work in whatever length unit the inputs share: **millimetres** (the project's boundary
    unit, :mod:`flose.conventions`) or the networks' **normalised units** (``flose.samples.Normalisation``:
    centred, divided by the diameter). The absolute thresholds of :class:`SolverParams` are in mm; for
    normalised inputs either pass ``params.in_units(norm.scale)`` (divides every absolute length by the
    mm-per-unit scale) or give the thresholds as fractions of the diameter (``*_frac`` fields, with
    ``diameter=1.0`` in normalised units). :meth:`PoseResult.to_mm` maps a result obtained in normalised
    units back to mm.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from flose.errors import import_open3d
from flose.geometry.pointcloud import estimate_normals
from flose.geometry.rigid import invert

ICP_MODES = ("point_to_point", "point_to_plane")


@dataclass(frozen=True)
class SolverParams:
    """Settings of the pose solvers. Defaults are the paper's (Flose, step 9), lengths in **mm**.

    RANSAC (correspondence-based, minimal sets of 3, Kabsch per hypothesis, most inliers wins)
        ransac_iterations: number of hypotheses (paper 1000).
        inlier_threshold: a correspondence is an inlier when ``|R T_i + t - T_hat_i| < threshold``
            (paper 1 cm = 10 mm), in the units of the inputs.
        inlier_threshold_frac: if set, the threshold is ``inlier_threshold_frac * diameter`` instead (the
            solver then needs ``diameter=``). 10 mm is 6.7 % of a 150 mm object.
        confidence: ``None`` runs all ``ransac_iterations`` (paper). A value in (0, 1) stops early like
            Open3D's ``RANSACConvergenceCriteria``: once ``k >= log(1 - c) / log(1 - w^3)`` hypotheses have been
            scored, ``w`` the best inlier ratio so far (checked after 64 samples, then after the samples that the
            current ``k`` asks for, at least 64 more).
        refit_iterations: Kabsch refits on the inliers of the winner (paper: 1). Each refit recomputes
            the inliers at the new pose; it stops early when the inlier set no longer changes.
        degenerate_tol: a minimal sample whose source or destination triangle has
            ``2 * area < degenerate_tol * longest_edge^2`` (collinear or coincident points) is discarded.
        sample_check: score only hypotheses that explain their own three correspondences within the
            threshold (cheap pre-test; a hypothesis that misses a point of its own sample is inconsistent at
            that threshold, like the pre-checks Open3D's checkers do). Skipped samples still count as
            iterations (as in Open3D).
        minimal_solver: ``"closed_form"`` (exact 3-point Kabsch via the triangle planes and a 2x2 polar
            factor; same R as the SVD to ~1e-14, several times faster on CPU) or ``"svd"`` (one batched 3x3
            SVD with the determinant correction).
        seed: seeds the torch generator that draws every minimal sample (results are reproducible).
        chunk_elements: at most this many (hypothesis, correspondence) residuals are held at once.
        device: torch device of the RANSAC (``None``: the device of torch inputs, else CPU).
        threads: torch CPU threads inside the RANSAC (set for the call, then restored; ``None`` leaves
            torch's setting). 1 is the fastest for these small kernels and by far the most robust when other
            work shares the CPU (docs/inference.md#how-the-solver-defaults-were-picked).

    ICP (target points against the model points Q)
        icp_iterations: maximum iterations (paper 3000).
        icp_max_distance: maximum correspondence distance (paper 1 cm = 10 mm), in input units;
            ``icp_max_distance_frac`` makes it a fraction of the diameter instead.
        icp_mode: ``"point_to_point"`` (Kabsch per iteration, Open3D's default and the paper's ICP)
            or ``"point_to_plane"`` (one 6x6 Gauss-Newton step per iteration; needs model normals,
            estimated by PCA when ``Q_normals`` is not given).
        icp_relative_fitness, icp_relative_rmse: stop when both the fitness and the inlier RMSE change by
            less than these fractions of their previous values between two iterations.
        icp_workers: threads of each cKDTree query (1 = no thread pool; -1 = all cores).
        icp_reuse_neighbours: re-query the KD-tree only for target points whose nearest model point may have
            changed (exact: same matches as a full query, by a triangle-inequality bound); False = a full
            query every iteration.
        icp_merge: in a batch, a problem whose pose comes within ``icp_merge`` x the maximum correspondence
            distance (RMS over its target points) of the pose of an earlier problem of its group (``IcpJob.group``,
            e.g. the hypotheses of one object), or of a stopped one, stops and returns that problem's result: it
            would follow about the same path. None: off (docs/speed.md#merging-icp-problems).
    """

    ransac_iterations: int = 1000
    inlier_threshold: float = 10.0
    inlier_threshold_frac: float | None = None
    confidence: float | None = None
    refit_iterations: int = 1
    degenerate_tol: float = 1e-3
    sample_check: bool = True
    minimal_solver: str = "closed_form"
    seed: int = 0
    chunk_elements: int = 1 << 22
    device: str | None = None
    threads: int | None = 1

    icp_iterations: int = 3000
    icp_max_distance: float = 10.0
    icp_max_distance_frac: float | None = None
    icp_mode: str = "point_to_point"
    icp_relative_fitness: float = 1e-6
    icp_relative_rmse: float = 1e-6
    icp_workers: int = 1
    icp_reuse_neighbours: bool = True
    icp_merge: float | None = None

    def __post_init__(self):
        if self.ransac_iterations < 1:
            raise ValueError(f"ransac_iterations must be >= 1, got {self.ransac_iterations}")
        if self.confidence is not None and not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1) or None, got {self.confidence}")
        if self.minimal_solver not in ("closed_form", "svd"):
            raise ValueError(f"minimal_solver must be 'closed_form' or 'svd', got {self.minimal_solver!r}")
        if self.icp_mode not in ICP_MODES:
            raise ValueError(f"icp_mode must be one of {ICP_MODES}, got {self.icp_mode!r}")
        if self.inlier_threshold <= 0 or self.icp_max_distance <= 0:
            raise ValueError("inlier_threshold and icp_max_distance must be > 0")
        if self.icp_merge is not None and not self.icp_merge > 0:
            raise ValueError(f"icp_merge must be > 0 or None, got {self.icp_merge}")

    def replace(self, **changes) -> "SolverParams":
        return dataclasses.replace(self, **changes)

    def in_units(self, mm_per_unit: float) -> "SolverParams":
        """The same settings for inputs in another length unit: absolute lengths are divided by
        ``mm_per_unit`` (e.g. ``norm.scale`` = the diameter for the networks' normalised units)."""
        s = float(mm_per_unit)
        if not s > 0:
            raise ValueError(f"mm_per_unit must be > 0, got {mm_per_unit}")
        return self.replace(inlier_threshold=self.inlier_threshold / s, icp_max_distance=self.icp_max_distance / s)

    def ransac_threshold(self, diameter: float | None = None) -> float:
        """The inlier threshold in input units (absolute, or the fraction of ``diameter``)."""
        return _resolve(self.inlier_threshold, self.inlier_threshold_frac, diameter, "inlier_threshold_frac")

    def icp_threshold(self, diameter: float | None = None) -> float:
        """The ICP maximum correspondence distance in input units."""
        return _resolve(self.icp_max_distance, self.icp_max_distance_frac, diameter, "icp_max_distance_frac")


def _resolve(absolute: float, frac: float | None, diameter: float | None, name: str) -> float:
    if frac is None:
        return float(absolute)
    if diameter is None or not diameter > 0:
        raise ValueError(f"SolverParams.{name} is set: pass diameter= (in the units of the points)")
    return float(frac) * float(diameter)


@dataclass
class PoseResult:
    """Output of a pose solver: the rigid map target -> model, ``T_hat ~ R @ T + t``.

    R: (3,3) rotation (det = +1, never a reflection); t: (3,) in the units of the inputs.
    inlier_ratio, n_inliers: correspondences ``(T[i], T_hat[i])`` within the inlier threshold at the final
        pose (the ratio is over all N correspondences).
    fitness, rmse: Open3D's ICP definitions at the final pose against the model points Q: the fraction of
        target points with a model point within the ICP distance, and the RMS distance of those (input units).
    iterations: per stage, e.g. ``{"ransac": hypotheses scored, "icp": ICP iterations}``.
    seconds: wall-clock time per stage plus ``"total"``.
    ok: False when the solver could not produce a pose (too few points, every sample degenerate, ...);
        ``R, t`` are then a fallback (identity rotation, centroid alignment) and ``message`` says why.
    inliers: (N,) bool mask of the correspondence inliers at the final pose (None without correspondences).
    info: stage-specific extras (e.g. ``ransac_inliers`` of the winning hypothesis, ``icp_converged``).
    """

    R: np.ndarray
    t: np.ndarray
    inlier_ratio: float
    n_inliers: int
    fitness: float
    rmse: float
    iterations: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    method: str = ""
    ok: bool = True
    message: str = ""
    inliers: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def model_to_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """The inverse map, model -> camera (``x_cam = R x_model + t``), the project's pose convention."""
        return invert(self.R, self.t)

    def as_matrix(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] = self.R
        M[:3, 3] = self.t
        return M

    def to_mm(self, norm) -> "PoseResult":
        """A result computed on normalised points (``flose.samples.Normalisation``: target
        ``(p - centre_t) / scale``, query ``(p - centre_q) / scale``) -> the same map in mm, camera -> model."""
        s = float(norm.scale)
        R = np.asarray(self.R, dtype=np.float64)
        t = s * np.asarray(self.t, dtype=np.float64) + np.asarray(norm.centre_q, dtype=np.float64) \
            - R @ np.asarray(norm.centre_t, dtype=np.float64)
        return dataclasses.replace(self, R=R.copy(), t=t, rmse=self.rmse * s,
                                   info={**self.info, "converted_from_normalised": s})


class ModelIndex:
    """The model points ``Q`` (M,3) with their normals and lazily built search structures.

    Build it once per object and pass it as ``Q`` to :func:`flose.registration.solve_pose` so that the
    KD-tree (and, for the Open3D solvers, the Open3D cloud) is not rebuilt for every image.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray | None = None):
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"model points must be (M, 3), got {pts.shape}")
        self.points = pts
        self._normals = None if normals is None else np.ascontiguousarray(np.asarray(normals, dtype=np.float64))
        if self._normals is not None and self._normals.shape != pts.shape:
            raise ValueError(f"model normals {self._normals.shape} do not match the points {pts.shape}")
        self._tree = None
        self._o3d = None

    def __len__(self) -> int:
        return len(self.points)

    @property
    def has_normals(self) -> bool:
        return self._normals is not None

    @property
    def normals(self) -> np.ndarray:
        """(M,3) unit normals: the given ones, else PCA normals (Open3D, 16 neighbours) oriented away from the
        centroid (right for closed, roughly convex shapes; point-to-plane ICP does not need the orientation)."""
        if self._normals is None:
            n = estimate_normals(self.points, k=16)
            flip = ((self.points - self.points.mean(0)) * n).sum(1) < 0
            n[flip] *= -1
            self._normals = n
        return self._normals

    @property
    def tree(self):
        """scipy ``cKDTree`` over the points (built on first use)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.points)
        return self._tree

    def o3d_cloud(self, with_normals: bool = False):
        """An ``open3d.geometry.PointCloud`` of the points (cached); with normals on request."""
        o3d = import_open3d()

        if self._o3d is None:
            self._o3d = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points))
        if with_normals and not self._o3d.has_normals():
            self._o3d.normals = o3d.utility.Vector3dVector(self.normals)
        return self._o3d

    @staticmethod
    def of(Q, Q_normals: np.ndarray | None = None) -> "ModelIndex":
        """``Q`` as a ModelIndex (returned as is when it already is one; ``Q_normals`` fill missing normals)."""
        if isinstance(Q, ModelIndex):
            if Q_normals is not None and not Q.has_normals:
                Q._normals = np.ascontiguousarray(np.asarray(Q_normals, dtype=np.float64))
            return Q
        return ModelIndex(_to_numpy(Q), None if Q_normals is None else _to_numpy(Q_normals))


def _to_numpy(x) -> np.ndarray:
    """numpy float64 copy-free view of a numpy array or a torch tensor (any device)."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)
