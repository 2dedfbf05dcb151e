import json

import numpy as np
import pytest

from tests.helpers.paths import shared_path
from flose.io.mesh import load_mesh
from flose.io.files import read_mask
from flose.geometry.camera import depth_to_points, project, sphere_bbox
from flose.geometry.render import Renderer
from flose.geometry.rigid import axis_angle_to_R, transform


@pytest.fixture(scope="module")
def lmo():
    root = shared_path("data", "real", "lmo")
    m = load_mesh(root / "models" / "obj_000005.ply", 5)
    gt = json.load(open(root / "test/000002/scene_gt.json"))["3"][0]
    cam = json.load(open(root / "test/000002/scene_camera.json"))["3"]
    K = np.array(cam["cam_K"]).reshape(3, 3)
    return root, m, K, np.array(gt["cam_R_m2c"]).reshape(3, 3), np.array(gt["cam_t_m2c"], dtype=float)


def test_silhouette_matches_real_lmo_mask(lmo):
    # The shared mask was ray-cast through pixel centres (OpenCV convention): our cast must agree exactly.
    root, m, K, R, t = lmo
    r = Renderer([m])
    d = r.render_depth(5, R, t, K, 640, 480)
    mask = read_mask(root / "test/000002/mask/000003_000000.png")
    assert (d > 0).sum() == mask.sum() == 4329
    assert ((d > 0) == mask).all()


def test_window_equals_full_crop_and_geometry(lmo):
    _, m, K, R, t = lmo
    r = Renderer([m])
    full = r.render(K, 640, 480, [(5, R, t)], shade=True)
    win = sphere_bbox(t, 201.4 / 2, K, 640, 480)
    part = r.render(K, 640, 480, [(5, R, t)], window=win, shade=True)
    x0, y0, x1, y1 = win
    assert np.array_equal(full.depth[y0:y1, x0:x1], part.depth)
    assert np.array_equal(full.rgb[y0:y1, x0:x1], part.rgb)
    assert (full.depth > 0).sum() == (part.depth > 0).sum()  # the window holds the whole object
    # model_xyz maps back to the camera points of the depth map
    pts, uv = depth_to_points(full.depth, K)
    mx = full.model_xyz[uv[:, 1], uv[:, 0]].astype(np.float64)
    assert np.abs(transform(mx, R, t) - pts).max() < 0.05
    # hit points lie on the mesh surface: close to some vertex of this dense model
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(m.vertices).query(mx[::50])
    assert np.median(dist) < 3.0
    # colour comes from the vertex colours (the can is mostly red/white), not the grey fallback
    assert full.rgb[full.depth > 0].std() > 5


def test_zbuffer_two_objects_and_plane():
    import trimesh

    from flose.types import ObjectModel

    box = trimesh.creation.box((40, 40, 40))
    a = ObjectModel(1, np.asarray(box.vertices, float), np.asarray(box.faces))
    b = ObjectModel(2, np.asarray(box.vertices, float) * 2, np.asarray(box.faces))
    K = np.array([[500, 0, 160], [0, 500, 120], [0, 0, 1.0]])
    r = Renderer([a, b])
    I = np.eye(3)
    out = r.render(K, 320, 240, [(1, I, [0, 0, 500]), (2, I, [0, 0, 800])], plane=(np.array([0, 0, 1.0]), 1000.0, None), shade=True)
    c = out.depth[120, 160]
    assert abs(c - 480) < 1e-3  # front face of the near box
    assert out.inst[120, 160] == 0
    assert abs(out.depth[120, 160 + 24] - 760) < 1e-3  # far box visible beside the near one
    assert out.inst[120, 160 + 24] == 1
    assert abs(out.depth[5, 5] - 1000) < 1e-3 and out.inst[5, 5] == -2  # plane z = 1000
    # a rotated pose casts the same depth as a rotated mesh
    Rz = axis_angle_to_R([0, 0, 1], 0.3)
    out2 = r.render(K, 320, 240, [(1, Rz, [0, 0, 500])])
    rot = ObjectModel(3, np.asarray(box.vertices, float) @ Rz.T, np.asarray(box.faces))
    out3 = Renderer([rot]).render(K, 320, 240, [(3, I, [0, 0, 500])])
    assert np.allclose(out2.depth, out3.depth, atol=1e-3)


def test_pixel_offset_shifts_projection():
    import trimesh

    from flose.types import ObjectModel

    box = trimesh.creation.box((40, 40, 40))
    a = ObjectModel(1, np.asarray(box.vertices, float), np.asarray(box.faces))
    K = np.array([[500, 0, 160.0], [0, 500, 120.0], [0, 0, 1.0]])
    r = Renderer([a])
    d0 = r.render_depth(1, np.eye(3), [0, 0, 500], K, 320, 240)
    d5 = r.render_depth(1, np.eye(3), [0, 0, 500], K, 320, 240, pixel_offset=0.5)
    # box spans u in [160-40.8, 160+40.8] at z=480: columns hit differ by the half-pixel shift
    cols0 = np.nonzero(d0[120] > 0)[0]
    cols5 = np.nonzero(d5[120] > 0)[0]
    assert cols5.min() == cols0.min() - 1 or cols5.max() == cols0.max() - 1
    uv = project(np.array([[20.0, 0, 480]]), K)
    assert abs(uv[0, 0] - (160 + 500 * 20 / 480)) < 1e-9
