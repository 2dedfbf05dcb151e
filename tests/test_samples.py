import numpy as np
import pytest
import trimesh

from flose.samples import Augment, Normalisation, QuerySet, lift_target, make_sample
from flose.types import ObjectModel
from flose.errors import FloseInputError
from flose.geometry.render import Renderer
from flose.geometry.rigid import axis_angle_to_R, transform


@pytest.fixture(scope="module")
def scene():
    box = trimesh.creation.box((80, 60, 40))
    m = ObjectModel(1, np.asarray(box.vertices, float), np.asarray(box.faces))
    K = np.array([[572.4, 0, 160], [0, 573.6, 120], [0, 0, 1.0]])
    R = axis_angle_to_R([1, 1, 0], 0.7)
    t = np.array([10.0, -5.0, 600.0])
    out = Renderer([m]).render(K, 320, 240, [(1, R, t)])
    return m, K, R, t, out.depth, out.depth > 0


def test_lift_and_normalisation_round_trip(scene):
    m, K, R, t, depth, mask = scene
    tc = lift_target(depth, K, mask)
    assert (tc.edge_dist > 0).sum() == mask.sum()
    diam = float(np.linalg.norm([80, 60, 40]))
    qs = QuerySet.build(m, diam, n=4096)
    s = make_sample(qs, tc, 512, np.random.default_rng(0), R, t)
    assert s.q.shape == s.t.shape == s.t_r.shape == (512, 3) and s.q.dtype == np.float32
    # T^r = R^T (T - t) in the query frame; undo the normalisation in the one place it lives
    t_mm = s.norm.target_to_mm(s.t)
    tr_mm = s.norm.query_to_mm(s.t_r)
    assert np.abs(transform(tr_mm, R, t) - t_mm).max() < 1e-3
    assert abs(np.linalg.norm(s.t.mean(0))) < 1e-5  # target centred
    # clean render at the GT pose: every target point lies on the model surface
    assert s.y_t.mean() == 1.0
    # the visible part of the box is a strict subset of its surface
    assert 0.1 < s.y_q.mean() < 0.9
    # normals of T face the camera
    assert ((s.norm.target_to_mm(s.t) * s.t_nrm).sum(1) < 0).mean() > 0.95


def test_augment_changes_points_but_keeps_shapes(scene):
    m, K, R, t, depth, mask = scene
    tc = lift_target(depth, K, mask)
    qs = QuerySet.build(m, 108.0, n=2048)
    a = make_sample(qs, tc, 256, np.random.default_rng(1), R, t, Augment(depth_noise_mm=2.0, dropout_ball=1.0))
    b = make_sample(qs, tc, 256, np.random.default_rng(1), R, t, None)
    assert a.t.shape == b.t.shape == (256, 3)
    assert not np.allclose(a.t, b.t)
    assert a.y_t.mean() < 1.0  # 2 mm noise pushes points off the surface beyond eps = 1.08 mm


def test_bad_masks(scene):
    m, K, R, t, depth, mask = scene
    with pytest.raises(FloseInputError, match="empty mask"):
        lift_target(depth, K, np.zeros_like(mask), where="mask.png")
    with pytest.raises(FloseInputError, match="valid depth"):
        lift_target(np.zeros_like(depth), K, mask, where="mask.png")
    with pytest.raises(FloseInputError, match="shape"):
        lift_target(depth, K, mask[:10], where="mask.png")
    n = Normalisation(np.zeros(3), np.array([1.0, 2, 3]), 100.0)
    assert np.allclose(n.target_to_mm(n.target(np.array([[5.0, 6, 7]]))), [[5, 6, 7]], atol=1e-4)
