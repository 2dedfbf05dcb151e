"""Pose solvers (flose.registration): recovery, robustness, ICP, reflections, batching, degenerate inputs, FPFH."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flose.synth.objects import builtin_objects
from flose.geometry.rigid import axis_angle_to_R, compose, random_rotation, rotation_angle_deg
from flose.registration import (ModelIndex, SolverParams, available_methods, fpfh_ransac_icp, icp, icp_batch, IcpJob, kabsch_batched,
                                kabsch_triplets, o3d_icp, ransac, ransac_batch, solve_pose, solve_pose_batch)
from tests.helpers.synthetic_problems import make_problem, pose_errors

CORR_METHODS = ["svd", "svd+icp", "ransac", "ransac+icp", "o3d-ransac", "o3d-ransac+o3d-icp", "ransac+o3d-icp"]
FAST_O3D = SolverParams(ransac_iterations=100)  # Open3D's RANSAC costs ~1 ms per hypothesis


@pytest.fixture(scope="module")
def objects():
    return {m.obj_id: m for m, _ in builtin_objects()}


def _params(method: str, **kw) -> SolverParams:
    return (FAST_O3D if method.startswith("o3d") else SolverParams()).replace(**kw)


def test_registry_lists_methods_and_rejects_unknown():
    m = available_methods()
    for name in ("svd", "svd+icp", "ransac", "ransac+icp", "o3d-ransac", "o3d-ransac+o3d-icp", "fpfh+icp"):
        assert name in m
    T = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(ValueError, match="unknown pose solver"):
        solve_pose(T, T, T, "ransac+nope")


@pytest.mark.parametrize("method", CORR_METHODS)
def test_exact_recovery_with_clean_correspondences(objects, method):
    rng = np.random.default_rng(1)
    pr = make_problem(objects[6], rng, n=512, outlier_frac=0.0, noise_mm=0.0, sensor_noise_mm=0.0)
    # the model sample contains the true model points of T: ICP's fixed point is then the exact pose
    Q = np.concatenate([pr.T_hat, pr.Q])
    r = solve_pose(pr.T, pr.T_hat, Q, method, params=_params(method))
    assert r.ok, r.message
    assert rotation_angle_deg(r.R, pr.R_gt) < 1e-5
    assert np.linalg.norm(r.t - pr.t_gt) < 1e-5
    assert r.n_inliers == 512 and r.inlier_ratio == 1.0 and r.fitness == 1.0 and r.rmse < 1e-6
    assert abs(np.linalg.det(r.R) - 1) < 1e-9
    assert r.seconds["total"] > 0


def test_point_to_plane_exact_too(objects):
    pr = make_problem(objects[1], np.random.default_rng(2), n=512, outlier_frac=0.0, noise_mm=0.0,
                      sensor_noise_mm=0.0)
    Q = ModelIndex(np.concatenate([pr.T_hat, pr.Q]), np.concatenate([np.tile([0.0, 0, 1], (512, 1)), pr.Q_normals]))
    r = solve_pose(pr.T, pr.T_hat, Q, "ransac+icp", params=SolverParams(icp_mode="point_to_plane"))
    assert rotation_angle_deg(r.R, pr.R_gt) < 1e-5 and np.linalg.norm(r.t - pr.t_gt) < 1e-5


@pytest.mark.parametrize("oid", [1, 6, 7])
def test_half_outliers_svd_fails_ransac_recovers(objects, oid):
    rng = np.random.default_rng(10 + oid)
    pr = make_problem(objects[oid], rng, n=1024, outlier_frac=0.5, noise_mm=1.0, outliers="box")
    mi = ModelIndex(pr.Q, pr.Q_normals)
    size = pr.diameter
    r_svd = solve_pose(pr.T, pr.T_hat, mi, "svd")
    e_svd = pose_errors(r_svd.R, r_svd.t, pr)
    assert e_svd[0] > 1.0 or e_svd[1] > 0.01 * size
    for method in ("ransac", "ransac+icp"):
        r = solve_pose(pr.T, pr.T_hat, mi, method)
        rot, tr = pose_errors(r.R, r.t, pr)
        assert r.ok and rot < 1.0 and tr < 0.01 * size, (method, rot, tr)
        assert abs(r.inlier_ratio - 0.5) < 0.03
        assert r.iterations["ransac"] == 1000


def test_80_percent_outliers(objects):
    rng = np.random.default_rng(3)
    pr = make_problem(objects[1], rng, n=1024, outlier_frac=0.8, noise_mm=1.0, outliers="surface")
    r = solve_pose(pr.T, pr.T_hat, ModelIndex(pr.Q), "ransac")
    rot, tr = pose_errors(r.R, r.t, pr)
    assert rot < 1.0 and tr < 0.01 * pr.diameter
    assert abs(r.inlier_ratio - 0.2) < 0.03
    # Open3D-style early stop still finds it (needs ~860 samples at w = 0.2)
    r2 = solve_pose(pr.T, pr.T_hat, ModelIndex(pr.Q), "ransac", params=SolverParams(confidence=0.999,
                                                                                   ransac_iterations=4000))
    rot2, tr2 = pose_errors(r2.R, r2.t, pr)
    assert rot2 < 1.0 and tr2 < 0.01 * pr.diameter
    assert 500 < r2.iterations["ransac"] < 4000


def test_early_stop_at_confidence(objects):
    pr = make_problem(objects[7], np.random.default_rng(4), n=1024, outlier_frac=0.5)
    r = ransac(pr.T, pr.T_hat, 10.0, SolverParams(confidence=0.999))
    assert r.ok and r.iterations == 64  # w ~ 0.5 -> ~52 samples needed, the first chunk holds 64
    assert rotation_angle_deg(r.R, pr.R_gt) < 1.0
    assert 0 < r.scored < r.iterations  # the sample check skips inconsistent triplets


@pytest.mark.parametrize("mode", [pytest.param("point_to_point", marks=pytest.mark.slow), "point_to_plane"])
def test_icp_converges_from_perturbation_on_partial_view(objects, mode):
    # point-to-point stops on a plateau of the sampled model (flat faces, ~2.7 mm sample spacing), a little
    # farther from the truth than point-to-plane
    tol_rot, tol_tr = (1.5, 2.0) if mode == "point_to_point" else (0.3, 0.5)
    rng = np.random.default_rng(5)
    for oid in (1, 7):
        pr = make_problem(objects[oid], rng, n=1024, outlier_frac=0.0)
        mi = ModelIndex(pr.Q, pr.Q_normals)
        for k in range(3):
            ang = np.radians(rng.uniform(5, 10))
            axis = rng.normal(size=3)
            dR = axis_angle_to_R(axis, ang)
            dt = rng.normal(size=3)
            dt *= 10.0 / np.linalg.norm(dt)
            # perturb about the object's centre (in the model frame)
            c = pr.T_hat.mean(0)
            R0, t0 = compose(dR, c + dt - dR @ c, pr.R_gt, pr.t_gt)
            assert rotation_angle_deg(R0, pr.R_gt) > 4.9
            params = SolverParams(icp_mode=mode)
            out = icp(pr.T, mi, R0, t0, params)
            rot, tr = pose_errors(out.R, out.t, pr)
            assert out.converged and rot < tol_rot and tr < tol_tr, (oid, mode, rot, tr, out.iterations)
            assert out.fitness > 0.99 and out.rmse < 2.0
            full = icp(pr.T, mi, R0, t0, params.replace(icp_reuse_neighbours=False))  # exact neighbour reuse
            assert np.allclose(full.R, out.R, atol=1e-12) and np.allclose(full.t, out.t, atol=1e-9)
            assert full.iterations == out.iterations and out.queried < full.queried
            ref = o3d_icp(pr.T, mi, R0, t0, params)  # Open3D agrees
            assert rotation_angle_deg(ref.R, out.R) < 0.2 and np.linalg.norm(ref.t - out.t) < 0.5


def test_never_a_reflection():
    rng = np.random.default_rng(6)
    T = rng.normal(size=(300, 3)) * 40
    mirror = T * np.array([1.0, 1.0, -1.0])  # a mirror image: the best "fit" would be a reflection
    for method in CORR_METHODS:
        r = solve_pose(T, mirror, T, method, params=_params(method))
        assert abs(np.linalg.det(r.R) - 1.0) < 1e-9 and np.allclose(r.R @ r.R.T, np.eye(3), atol=1e-9), method
    src = torch.randn(2000, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    dst = src * torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)
    for R in (kabsch_triplets(src, dst)[0], kabsch_batched(src, dst)[0]):
        assert torch.allclose(torch.linalg.det(R), torch.ones(2000, dtype=torch.float64), atol=1e-9)


def test_closed_form_triplet_kabsch_equals_svd():
    g = torch.Generator().manual_seed(1)
    src = torch.randn(5000, 3, 3, dtype=torch.float64, generator=g) * 50
    dst = torch.randn(5000, 3, 3, dtype=torch.float64, generator=g) * 50 + 100
    R1, t1, ok = kabsch_triplets(src, dst)
    R2, t2 = kabsch_batched(src, dst)
    assert ok.all()
    assert (R1 - R2).abs().max() < 1e-9 and (t1 - t2).abs().max() < 1e-7
    # exact data
    R = torch.from_numpy(random_rotation(np.random.default_rng(2)))
    R3, t3, _ = kabsch_triplets(src, src @ R.T + 5.0)
    assert (R3 - R).abs().max() < 1e-12 and (t3 - 5.0).abs().max() < 1e-10
    # collinear / coincident samples are flagged
    line = torch.tensor([[[0.0, 0, 0], [1, 1, 1], [2, 2, 2]], [[1.0, 2, 3]] * 3], dtype=torch.float64)
    assert not kabsch_triplets(line, line)[2].any()


@pytest.mark.parametrize("confidence", [None, 0.999])
def test_batched_objects_equal_per_object(objects, confidence):
    rng = np.random.default_rng(7)
    probs = [make_problem(objects[oid], rng, n=n, outlier_frac=f)
             for oid, n, f in [(1, 1024, 0.5), (6, 300, 0.2), (7, 700, 0.7), (5, 64, 0.4)]]
    params = SolverParams(confidence=confidence)
    pairs = [(p.T, p.T_hat) for p in probs]
    batch = ransac_batch(pairs, 10.0, params)
    for p, b in zip(probs, batch):
        single = ransac(p.T, p.T_hat, 10.0, params)
        assert np.allclose(single.R, b.R, atol=1e-9) and np.allclose(single.t, b.t, atol=1e-7)
        assert single.n_inliers == b.n_inliers and single.hypothesis_inliers == b.hypothesis_inliers
        assert single.iterations == b.iterations and (single.inliers == b.inliers).all()
    if confidence is not None:  # objects stop at different iteration counts
        assert len({b.iterations for b in batch}) > 1
    # the full interface, with refinement
    items = [(p.T, p.T_hat, ModelIndex(p.Q)) for p in probs]
    res_b = solve_pose_batch(items, "ransac+icp", params=params)
    for (T, Th, Q), rb in zip(items, res_b):
        rs = solve_pose(T, Th, Q, "ransac+icp", params=params)
        assert np.allclose(rs.R, rb.R, atol=1e-9) and np.allclose(rs.t, rb.t, atol=1e-7)
        assert rs.iterations == rb.iterations and rb.info["batch_size"] == 4


@pytest.mark.parametrize("mode", ["point_to_point", "point_to_plane"])
def test_icp_batch_equals_one_problem_at_a_time(objects, mode):
    """Hypotheses of two objects (sharing a ModelIndex each) with different starts, sizes and a too-small
    target: every problem keeps its own iterations, stop reason and pose; each model is queried once per
    iteration for all of its problems."""
    rng = np.random.default_rng(11)
    params = SolverParams(icp_mode=mode)
    jobs = []
    for oid, n in ((1, 400), (7, 250)):
        pr = make_problem(objects[oid], rng, n=n, outlier_frac=0.1)
        mi = ModelIndex(pr.Q, pr.Q_normals)
        for k in range(5):
            dR = axis_angle_to_R(rng.normal(size=3), np.radians(rng.uniform(3, 40)))
            R0, t0 = compose(dR, rng.normal(size=3) * 8.0, pr.R_gt, pr.t_gt)
            jobs.append(IcpJob(pr.T, mi, R0, t0))
    jobs.append(IcpJob(pr.T[:2], mi, pr.R_gt, pr.t_gt))  # too few points: reported, not crashing the batch

    class Counting:  # counts the KD-tree calls of a model
        def __init__(self, tree):
            self.tree, self.calls = tree, 0

        def query(self, *a, **kw):
            self.calls += 1
            return self.tree.query(*a, **kw)

    models = [jobs[0].model, jobs[5].model]
    for m in models:
        m._tree = Counting(m.tree)
    batch = icp_batch(jobs, params)
    calls = [m.tree.calls for m in models]
    for m in models:
        m._tree = m.tree.tree
    singles = [icp(j.T, j.model, j.R0, j.t0, params) for j in jobs]
    for b, s in zip(batch, singles):
        assert np.allclose(b.R, s.R, atol=1e-9) and np.allclose(b.t, s.t, atol=1e-6)
        assert b.iterations == s.iterations and b.converged == s.converged and b.message == s.message
        assert b.fitness == pytest.approx(s.fitness) and b.rmse == pytest.approx(s.rmse, abs=1e-9)
    assert not batch[-1].converged and "need >= 3 points" in batch[-1].message
    assert len({b.iterations for b in batch[:-1]}) > 2  # problems stopped at their own iteration
    assert max(b.iterations for b in batch) < params.icp_iterations
    for c, group in zip(calls, (batch[:5], batch[5:10])):  # at most one query per model and iteration
        assert c <= 1 + max(b.iterations for b in group)


def test_degenerate_inputs_are_flagged_not_crashing():
    Q = np.random.default_rng(8).normal(size=(100, 3)) * 30
    same = np.tile([[1.0, 2.0, 3.0]], (3, 1))
    line = np.outer(np.arange(50.0), [1.0, 2.0, 0.5])
    for method in ("svd", "svd+icp", "ransac", "ransac+icp", "o3d-ransac", "o3d-ransac+o3d-icp"):
        p = _params(method)
        for T, why in ((same, "degenerate"), (line, "degenerate"), (same[:2], ">= 3"), (np.zeros((0, 3)), ">= 3")):
            r = solve_pose(T, T + 1.0, Q, method, params=p)
            assert not r.ok, (method, len(T))
            assert r.message, method
            if not method.startswith("o3d") or why == ">= 3":
                assert why in r.message or "collinear" in r.message, (method, r.message)
            assert np.allclose(r.R, np.eye(3)) and np.isfinite(r.t).all()
    # malformed inputs are errors with a clear message
    with pytest.raises(ValueError, match="shape"):
        solve_pose(np.zeros((5, 3)), np.zeros((4, 3)), Q)
    bad = np.ones((5, 3))
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        solve_pose(bad, np.ones((5, 3)), Q)
    with pytest.raises(ValueError, match="diameter"):
        solve_pose(Q, Q, Q, params=SolverParams(inlier_threshold_frac=0.05))
    # a batch with a degenerate object: the others are still solved
    rng = np.random.default_rng(9)
    T = rng.normal(size=(200, 3)) * 40
    outs = ransac_batch([(T, T + 3.0), (same, same), (same[:1], same[:1])], 10.0)
    assert outs[0].ok and np.allclose(outs[0].t, 3.0) and not outs[1].ok and not outs[2].ok


def test_units_fraction_of_diameter_and_normalised_inputs(objects):
    from flose.samples import Normalisation

    pr = make_problem(objects[7], np.random.default_rng(11), n=1024, outlier_frac=0.5)
    ref = solve_pose(pr.T, pr.T_hat, pr.Q, "ransac+icp")
    # thresholds as fractions of the diameter (10 mm)
    frac = SolverParams(inlier_threshold_frac=10.0 / pr.diameter, icp_max_distance_frac=10.0 / pr.diameter)
    r = solve_pose(pr.T, pr.T_hat, pr.Q, "ransac+icp", params=frac, diameter=pr.diameter)
    assert np.allclose(r.R, ref.R, atol=1e-9) and np.allclose(r.t, ref.t, atol=1e-6)
    # the same problem in the networks' normalised units, mapped back to mm
    norm = Normalisation(centre_q=np.zeros(3), centre_t=pr.T.mean(0), scale=pr.diameter)
    rn = solve_pose(norm.target(pr.T).astype(np.float64), norm.query(pr.T_hat).astype(np.float64),
                    norm.query(pr.Q).astype(np.float64), "ransac+icp", params=SolverParams().in_units(norm.scale))
    mm = rn.to_mm(norm)
    assert rotation_angle_deg(mm.R, ref.R) < 0.05 and np.linalg.norm(mm.t - ref.t) < 0.1
    assert abs(mm.rmse - ref.rmse) < 0.05 and rn.n_inliers == pytest.approx(ref.n_inliers, abs=5)
    # model -> camera
    Rc, tc = r.model_to_camera()
    assert rotation_angle_deg(Rc, pr.R_cam) < 1.0 and np.linalg.norm(tc - pr.t_cam) < 1.5


def test_torch_inputs(objects):
    pr = make_problem(objects[1], np.random.default_rng(12), n=512, outlier_frac=0.5)
    r_np = solve_pose(pr.T, pr.T_hat, pr.Q, "ransac")
    r_t = solve_pose(torch.from_numpy(pr.T).float(), torch.from_numpy(pr.T_hat).float(), torch.from_numpy(pr.Q),
                     "ransac")
    assert rotation_angle_deg(r_np.R, r_t.R) < 0.01 and np.linalg.norm(r_np.t - r_t.t) < 0.01


def test_fpfh_baseline_on_a_well_sampled_asymmetric_shape(objects):
    rng = np.random.default_rng(13)
    pr = make_problem(objects[1], rng, n=4096, outlier_frac=0.0, partial=False)  # the drill, all around
    r = fpfh_ransac_icp(pr.T, ModelIndex(pr.Q, pr.Q_normals), pr.diameter, T_viewpoint=None, icp="ours")
    rot, tr = pose_errors(r.R, r.t, pr)
    assert r.ok and rot < 2.0 and tr < 2.0, (rot, tr)
    assert r.fitness > 0.95
    assert set(r.seconds) >= {"features", "ransac", "icp", "total"}


@pytest.mark.parametrize("mode", ["point_to_point", "point_to_plane"])
def test_icp_merge_returns_the_result_of_the_problem_a_hypothesis_reaches(objects, mode):
    """Hypotheses of one object (same target points, one group): starts that reach an earlier problem's pose stop
    early and return exactly its result; the others, and every problem outside a group, are what they are alone;
    groups are never mixed."""
    rng = np.random.default_rng(5)
    pr = make_problem(objects[1], rng, n=400, outlier_frac=0.1)
    mi = ModelIndex(pr.Q, pr.Q_normals)
    starts = []
    for deg in (5, 6, 8, 170):  # three that converge to the same pose, one from far away
        dR = axis_angle_to_R(rng.normal(size=3), np.radians(deg))
        starts.append(compose(dR, rng.normal(size=3) * 3.0, pr.R_gt, pr.t_gt))
    params = SolverParams(icp_mode=mode)
    jobs = [IcpJob(pr.T, mi, R0, t0, group=0) for R0, t0 in starts]
    jobs += [IcpJob(pr.T, mi, R0, t0, group=1) for R0, t0 in starts[:1]]  # another group: never merged into group 0
    jobs += [IcpJob(pr.T, mi, R0, t0) for R0, t0 in starts[1:2]]  # no group
    alone = icp_batch(jobs, params)
    merged = icp_batch(jobs, params.replace(icp_merge=0.3))
    m = [("the pose of problem" in o.message) for o in merged]
    assert any(m[1:3]) and not m[0] and not any(m[4:])
    for k, (a, o) in enumerate(zip(alone, merged)):
        if m[k]:
            ref = int(o.message.rsplit("problem ", 1)[1].split("'")[0])
            assert ref < 4 and ref != k
            assert np.array_equal(o.R, merged[ref].R) and np.array_equal(o.t, merged[ref].t)
            assert o.iterations < a.iterations
            assert rotation_angle_deg(o.R, a.R) < 1.0  # about where it would have stopped alone
        else:
            assert np.array_equal(o.R, a.R) and np.array_equal(o.t, a.t) and o.iterations == a.iterations
    with pytest.raises(ValueError, match="icp_merge"):
        SolverParams(icp_merge=0.0)
