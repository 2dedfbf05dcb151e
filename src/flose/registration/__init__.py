"""Pose solvers (pipeline step 9): correspondences ``T[i] <-> T_hat[i]`` -> rigid map target -> model.

Entry point: ``solve_pose(T, T_hat, Q, method="ransac+icp", Q_normals=None, params=SolverParams(), diameter=None)``
(:mod:`flose.registration.solve`; several objects at once: ``solve_pose_batch``). Parameters, results, units
(mm or the networks' normalised units) and the direction of the map are described in
:mod:`flose.registration.types`; the caller inverts the result (``PoseResult.model_to_camera()``).

Defaults (the paper's parameters): our batched torch RANSAC, 1000 minimal samples of 3 correspondences, inlier
threshold 10 mm, most inliers wins, one Kabsch refit on the inliers; then our ICP of T against Q,
point-to-point, at most 3000 iterations, 10 mm, relative changes 1e-6.

Why (``benchmarks/bench_registration.py``, 2 CPU cores under a load average of ~3.6, N = 1024, 50 trials per row):

* RANSAC: ours 6-11 ms per object (5-7 ms CPU) for 1000 iterations vs 0.9-1.07 s (590-715 ms CPU) for Open3D's
  ``registration_ransac_based_on_correspondence``, same success (100 % at 20/50/80 % outliers and with the
  paper's Fig. 5 error profile), about 100x. Early stop at 0.999 (``confidence=0.999``) saves 1-3 ms at high
  inlier ratios and costs a few at 80 % outliers, so the default keeps the paper's fixed 1000 samples (a cost
  that does not depend on the inlier ratio).
* ICP: ours and Open3D's reach the same poses (same matches, same criteria). One problem alone from a RANSAC
  start (N = 1024, 14 point-to-point iterations; idle machine, ``--skip ransac,scaling,batched,fpfh,pipeline``):
  ours 13.3 ms (10.6 ms before ICP became batched: the batch set-up and the 4-candidate neighbour test cost more
  than they save over few iterations), Open3D 7.1 ms wall / 11.8 ms CPU (2 threads); from GT + 5-10 deg
  (52 iterations): 61 vs 21 ms wall (38 CPU). The pipeline batches ICP, where ours wins (next item). Ours also
  stops on match cycles, where Open3D's point-to-plane
  ICP runs to its 3000-iteration limit (p90 0.9-1.8 s). Point-to-plane is faster (4 iterations, 5 ms) and more
  accurate on asymmetric shapes but slides along the symmetry of shape-symmetric objects (84 % vs 100 % success
  over the 7 built-in objects), so the default is point-to-point (``SolverParams(icp_mode="point_to_plane")``
  opts in).
* Batched ICP (:func:`icp_batch`, what :func:`solve_pose_batch` and the pipeline use): the ICP problems of an
  image (every hypothesis of every object) run together, each with its own stopping rule; per problem 1.38x
  faster than one at a time with 4 objects x 1 hypothesis, 2.6-2.7x with 16-64 hypotheses, identical poses
  (``benchmarks/bench_icp_batch.py``, N = 256, results in ``benchmarks/results_bench_icp_batch.json``). In
  ``flose predict`` at the paper's setting the solver stage takes 49 ms per object (57 ms before).
* Several hypotheses per object (``PoseEstimator(hypotheses=H, select=...)``): one is kept by ICP fitness (the
  paper's criterion) or by :func:`flose.registration.verify.depth_consistency` (the model rendered at each pose
  against the observed depth; ``benchmarks/bench_hypotheses.py``).
* Whole solver stage (RANSAC + refit + ICP + evaluation, one problem, N = 1024): 20-24 ms wall median per
  object, vs 0.29-0.36 s with Open3D's RANSAC (1000 iterations) + ICP, and 12-290 ms with Open3D's early stop
  (load average 1.2-1.8).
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
