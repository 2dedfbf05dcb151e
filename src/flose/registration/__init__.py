"""Pose solvers (the paper, Sec. 3, the last step): correspondences ``T[i] <-> T_hat[i]`` -> rigid map target -> model.

Entry point: ``solve_pose(T, T_hat, Q, method="ransac+icp", Q_normals=None, params=SolverParams(), diameter=None)``
(:mod:`flose.registration.solve`; several objects at once: ``solve_pose_batch``). Parameters, results, units
(mm or the networks' normalised units) and the direction of the map are described in
:mod:`flose.registration.types`; the caller inverts the result (``PoseResult.model_to_camera()``).

Defaults (the paper's parameters): our batched torch RANSAC, 1000 minimal samples of 3 correspondences, inlier
threshold 10 mm, most inliers wins, one Kabsch refit on the inliers; then our ICP of T against Q,
point-to-point, at most 3000 iterations, 10 mm, relative changes 1e-6.

Why these defaults: our RANSAC matches Open3D's success at a fraction of the cost, and our ICP reaches the same
poses as Open3D's while running every hypothesis of every object of an image as one batch (:func:`icp_batch`, what
:func:`solve_pose_batch` and the pipeline use). Point-to-point is the default because point-to-plane slides along
the symmetry of shape-symmetric objects. The paper's fixed 1000 samples are kept (no early stop) so the cost does
not depend on the inlier ratio. Measurements: docs/inference.md#how-the-solver-defaults-were-picked and
docs/speed.md#solver-stage.

Several hypotheses per object (``PoseEstimator(hypotheses=H, select=...)``): one is kept by ICP fitness (the
paper's criterion) or by :func:`flose.registration.verify.depth_consistency` (the model rendered at each pose
against the observed depth).
"""

from flose.registration.ransac import RansacOutput, kabsch_batched, kabsch_triplets, ransac, ransac_batch
from flose.registration.icp import IcpJob, IcpOutput, evaluate, icp, icp_batch
from flose.registration.baselines import fpfh_ransac_icp, o3d_icp, o3d_ransac
from flose.registration.solve import (DEFAULT_METHOD, available_methods, register_initialiser, register_refiner,
                                      solve_pose, solve_pose_batch)
from flose.registration.types import ModelIndex, PoseResult, SolverParams
from flose.registration.verify import DepthCheck, DepthObservation, depth_consistency

__all__ = [
    "DEFAULT_METHOD",
    "DepthCheck",
    "DepthObservation",
    "IcpJob",
    "IcpOutput",
    "ModelIndex",
    "PoseResult",
    "RansacOutput",
    "SolverParams",
    "available_methods",
    "depth_consistency",
    "evaluate",
    "fpfh_ransac_icp",
    "icp",
    "icp_batch",
    "kabsch_batched",
    "kabsch_triplets",
    "o3d_icp",
    "o3d_ransac",
    "ransac",
    "ransac_batch",
    "register_initialiser",
    "register_refiner",
    "solve_pose",
    "solve_pose_batch",
]
