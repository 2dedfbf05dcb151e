"""Depth verification of pose hypotheses (flose.registration.verify)."""

import numpy as np
import pytest

from flose.synth.objects import builtin_objects
from flose.geometry.render import ModelScene, Renderer
from flose.geometry.rigid import axis_angle_to_R
from flose.registration.verify import DepthObservation, depth_consistency

K = np.array([[572.0, 0, 320.0], [0, 572.0, 240.0], [0, 0, 1]])


@pytest.fixture(scope="module")
def scene():
    model = {m.obj_id: m for m, _ in builtin_objects()}[1]  # drill-like, asymmetric
    R = axis_angle_to_R([0.4, -0.9, 0.3], 1.2)
    t = np.array([20.0, -10.0, 700.0])
    d = Renderer([model]).render_depth(1, R, t, K, 640, 480)
    depth = d.copy()
    depth[depth == 0] = 900.0  # a wall behind the object
    mask = d > 0
    diam = float(np.linalg.norm(model.vertices.max(0) - model.vertices.min(0)))
    return ModelScene(model), DepthObservation.of(depth, mask, K), R, t, diam


def test_true_pose_scores_high(scene):
    sc, obs, R, t, diam = scene
    c = depth_consistency(sc, obs, R, t, diam)
    assert c.explained > 0.97 and c.violation < 0.02 and c.score > 0.95
    assert 0 < c.rays <= 4096


def test_wrong_poses_score_lower(scene):
    sc, obs, R, t, diam = scene
    good = depth_consistency(sc, obs, R, t, diam).score
    flipped = axis_angle_to_R([0.0, 1.0, 0.0], np.pi)  # 180 deg about the model's y axis
    assert depth_consistency(sc, obs, R @ flipped, t, diam).score < good - 0.2
    # in front of the observed surface: the model occupies seen-through space -> violation
    near = depth_consistency(sc, obs, R, t - np.array([0, 0, 0.3 * diam]), diam)
    assert near.violation > 0.5 and near.score < 0.5
    # behind the observed surface (occluded): no violation, but it explains nothing of the mask
    far = depth_consistency(sc, obs, R, t + np.array([0, 0, 0.5 * diam]), diam)
    assert far.violation < 0.05 and far.explained < 0.05
    # outside the image: nothing to compare, score 0
    assert depth_consistency(sc, obs, R, t + np.array([5000.0, 0, 0]), diam).score == 0.0


def test_missing_depth_and_empty_mask(scene):
    sc, obs, R, t, diam = scene
    assert depth_consistency(sc, DepthObservation.of(np.zeros_like(obs.depth), obs.mask, K), R, t, diam).score == 0.0
    assert depth_consistency(sc, DepthObservation.of(obs.depth, np.zeros_like(obs.mask), K), R, t, diam).score == 0.0
    assert depth_consistency(sc, obs, np.full((3, 3), np.nan), t, diam).score == 0.0
    with pytest.raises(ValueError, match="shape"):
        DepthObservation.of(obs.depth, obs.mask[:10], K)


def _textured_sphere(n=4000, seed=0):
    """Points on a sphere of radius 50 mm (a shape every rotation about its centre fits equally well) and a
    smooth 'texture' feature per point that does depend on where on the sphere the point is."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3))
    P = 50.0 * P / np.linalg.norm(P, axis=1, keepdims=True)
    u = P / 50.0
    F = np.stack([np.cos(3 * u[:, 0]), np.sin(3 * u[:, 0]), u[:, 1], u[:, 2] ** 2, np.sin(2 * u[:, 1] + u[:, 2])], 1)
    return P, F


def test_appearance_agreement_tells_a_turned_pose_that_fits_the_shape():
    from scipy.spatial import cKDTree

    from flose.registration.verify import appearance_agreement

    Q, Fq = _textured_sphere(seed=0)
    P_model, Ft = _textured_sphere(1500, seed=1)  # observed points: other samples of the same surface
    vis = P_model[:, 2] < 0  # the half facing the camera
    R = axis_angle_to_R([0.2, 0.7, -0.4], 0.8)
    t = np.array([10.0, -5.0, 600.0])
    P_cam = P_model[vis] @ R.T + t
    tree, diam = cKDTree(Q), 100.0
    good = appearance_agreement(P_cam, Ft[vis], R, t, tree, Fq, diam)
    assert good.score > 0.95 and good.covered > 0.99 and good.points == int(vis.sum())
    turned = R @ axis_angle_to_R([0.0, 1.0, 0.0], np.pi)  # puts the same sphere in the same place
    bad = appearance_agreement(P_cam, Ft[vis], turned, t, tree, Fq, diam)
    assert bad.covered > 0.99  # geometrically it explains every point...
    assert bad.score < good.score - 0.3  # ...but the texture is in the wrong place
    # a pose that puts the model far from every observed point (beyond 5 % of the diameter) pairs nothing
    off = appearance_agreement(P_cam, Ft[vis], R, t + np.array([0.0, 0.0, 3 * diam]), tree, Fq, diam)
    assert off.points == 0 and off.score == 0.0
    assert appearance_agreement(P_cam, Ft[vis], np.full((3, 3), np.nan), t, tree, Fq, diam).points == 0
    with pytest.raises(ValueError, match="features"):
        appearance_agreement(P_cam, Ft[vis][:10], R, t, tree, Fq, diam)
