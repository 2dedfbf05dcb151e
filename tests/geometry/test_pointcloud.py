import numpy as np
import trimesh

from flose.types import ObjectModel
from flose.geometry.camera import depth_to_points, project
from flose.geometry.pointcloud import (estimate_normals, farthest_point_sampling, resample_indices, sample_surface,
                                       voxel_subsample)


def _box():
    b = trimesh.creation.box((100, 60, 40))
    return ObjectModel(1, np.asarray(b.vertices, float), np.asarray(b.faces))


def test_sample_surface_on_faces_and_area_uniform():
    m = _box()
    pts, nrm, fid = sample_surface(m, 20000, np.random.default_rng(0))
    half = np.array([50, 30, 20])
    on_face = np.isclose(np.abs(pts), half, atol=1e-6).any(1)
    assert on_face.all() and (np.abs(pts) <= half + 1e-6).all()
    # area fractions: faces of 100x60 (2x), 100x40, 60x40 -> z-faces get 6000/(6000+4000+2400)
    frac_z = np.isclose(np.abs(pts[:, 2]), 20, atol=1e-6).mean()
    assert abs(frac_z - 6000 / 12400) < 0.015
    assert np.allclose(np.linalg.norm(nrm, axis=1), 1)
    assert ((pts * nrm).sum(1) > 0).all()  # box normals point outward


def test_normals_face_the_camera():
    # a plane z = 500 seen from the origin: normals (0, 0, -1)
    K = np.array([[500, 0, 32], [0, 500, 24], [0, 0, 1.0]])
    depth = np.full((48, 64), 500.0, np.float32)
    pts, uv = depth_to_points(depth, K)
    assert np.allclose(project(pts, K), uv)
    n = estimate_normals(pts, towards=np.zeros(3))
    assert np.allclose(n, [0, 0, -1], atol=1e-6)


def test_fps_spreads_and_voxel_one_per_cell():
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(size=(1000, 3)) * 0.1, rng.normal(size=(10, 3)) * 0.1 + 10])
    idx = farthest_point_sampling(pts, 8)
    assert (idx >= 1000).sum() >= 1  # the far cluster is reached immediately
    assert len(set(idx.tolist())) == 8
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(4)), -1).reshape(-1, 3) * 10.0
    dense = np.repeat(g, 5, 0) + rng.uniform(-2, 2, size=(320, 3))
    sel = voxel_subsample(dense, 10.0)
    assert len(sel) == len(np.unique(np.floor(dense / 10.0), axis=0))
    r = resample_indices(5, 12, rng)
    assert len(r) == 12 and set(r.tolist()) == set(range(5))
    assert len(set(resample_indices(50, 12, rng).tolist())) == 12
