"""Tests of the built-in procedural objects (flose.synth.objects).

Geometry checks use exact closest points on the triangle surface (Open3D RaycastingScene), so a
symmetry is tested against the surface, not just against the vertex set.
"""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import cdist

from flose.geometry.mesh import compute_model_info
from flose.io.bop import model_info_to_json
from flose.io.mesh import save_ply
from flose.synth import objects as objmod
from flose.synth.objects import BUILTIN_NAMES, builtin_objects

o3d = pytest.importorskip("open3d")

OBJS = builtin_objects("all")  # the whole catalogue, the hard objects included
BY_NAME = {BUILTIN_NAMES[m.obj_id]: (m, s) for m, s in OBJS}
IDS = [BUILTIN_NAMES[m.obj_id] for m, _ in OBJS]

SHAPE_TOL_MM = 1.0  # a symmetry must map every vertex to within this of the surface
COLOR_TOL = 20  # max per-channel difference (0..255) for "same colour"


# --------------------------------------------------------------------------------------------- helpers


def rot4(axis, angle):
    """4x4 rotation by ``angle`` (rad) about a unit axis through the origin."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    x, y, z = axis
    c, s, C = math.cos(angle), math.sin(angle), 1 - math.cos(angle)
    R = np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                  [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                  [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])
    T = np.eye(4)
    T[:3, :3] = R
    return T


def make_scene(V, F):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(V, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(F, dtype=np.uint32)))
    return scene


def closest_on_surface(model, pts):
    """Closest surface points of ``model`` to pts (N, 3): distances (N,), colours (N, 3) float.

    The colour at a closest point is the barycentric interpolation of its face's vertex colours
    (barycentrics recomputed here from the point and the triangle).
    """
    scene = make_scene(model.vertices, model.faces)
    ans = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(pts, dtype=np.float32)))
    cp = ans["points"].numpy().astype(np.float64)
    fid = ans["primitive_ids"].numpy().astype(np.int64)
    tri = model.vertices[model.faces[fid]]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, cp - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-18)
    wb = (d11 * d20 - d01 * d21) / den
    wc = (d00 * d21 - d01 * d20) / den
    w = np.clip(np.stack([1 - wb - wc, wb, wc], 1), 0, 1)
    w /= w.sum(1, keepdims=True)
    col = np.einsum("nk,nkc->nc", w, model.vertex_colors[model.faces[fid]].astype(np.float64))
    return np.linalg.norm(cp - pts, axis=1), col


def symmetry_check(model, T):
    """Apply the 4x4 transform T to the vertices; return (max surface distance mm, colour agreement fraction)."""
    P = model.vertices @ T[:3, :3].T + T[:3, 3]
    dist, col = closest_on_surface(model, P)
    diff = np.abs(col - model.vertex_colors.astype(np.float64)).max(axis=1)
    return float(dist.max()), float((diff <= COLOR_TOL).mean()), diff


def components(model):
    """Vertex labels of the connected shells of a mesh."""
    F = model.faces
    n = len(model.vertices)
    rows = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    cols = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    return connected_components(g, directed=False)


def brute_diameter(V, chunk=1024):
    best = 0.0
    for i in range(0, len(V), chunk):
        best = max(best, float(cdist(V[i:i + chunk], V).max()))
    return best


# The candidate rotations every object is probed with: 90/180/270 deg about x, y, z.
CANDIDATES = [(ax, k) for ax in range(3) for k in (1, 2, 3)]


def declared_contains(sym, T):
    """Is the rotation T (about a coordinate axis through the origin) in the declared symmetry group?"""
    if np.allclose(T, np.eye(4)):
        return True
    for S in sym.discrete:
        if np.allclose(S, T, atol=1e-9):
            return True
    for axis, offset in sym.continuous:
        # A rotation about `axis` through `offset`: R axis == axis and t == -R offset + offset.
        R = T[:3, :3]
        if np.allclose(R @ axis, axis, atol=1e-9) and np.allclose(T[:3, 3], -R @ offset + offset, atol=1e-9):
            return True
    return False


# --------------------------------------------------------------------------------------------- basic


def test_set_covers_the_cases():
    assert len(OBJS) >= 6
    assert [m.obj_id for m, _ in OBJS] == list(range(1, len(OBJS) + 1))
    assert set(BUILTIN_NAMES) == {m.obj_id for m, _ in OBJS}
    assert all(isinstance(v, str) and v for v in BUILTIN_NAMES.values())
    disc = [m.obj_id for m, s in OBJS if len(s.discrete)]
    cont = [m.obj_id for m, s in OBJS if len(s.continuous)]
    assert disc == [BY_NAME["box"][0].obj_id]
    assert cont == [BY_NAME["bowl"][0].obj_id]
    for name in ("drill", "can", "mug", "bracket", "bunny", "label_can"):
        assert not BY_NAME[name][1].is_symmetric


def test_default_set_and_selection():
    assert [m.obj_id for m, _ in builtin_objects()] == list(objmod.DEFAULT_IDS) == [1, 2, 3, 4, 5, 6, 7]
    assert set(objmod.HARD_IDS) == set(BUILTIN_NAMES) - set(objmod.DEFAULT_IDS)
    assert [m.obj_id for m, _ in builtin_objects("8,1")] == [1, 8]
    assert [m.obj_id for m, _ in builtin_objects([5, 8, 5])] == [5, 8]
    for bad in ("9", "one", "", [0]):
        with pytest.raises(ValueError, match="catalogue|ids like"):
            builtin_objects(bad)


@pytest.mark.parametrize("name", IDS)
def test_mesh_basics(name):
    m, _ = BY_NAME[name]
    V, F = m.vertices, m.faces
    assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3
    assert F.dtype == np.int64 and F.ndim == 2 and F.shape[1] == 3 and len(F) > 0
    assert F.min() >= 0 and F.max() < len(V)
    assert len(np.unique(F)) == len(V), "unreferenced vertices"
    assert np.all((F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2]))
    assert 1000 <= len(V) <= 6000
    assert np.isfinite(V).all()
    # BOP: origin at the centre of the bounding box.
    c = 0.5 * (V.min(0) + V.max(0))
    assert np.linalg.norm(c) < 0.5
    size = V.max(0) - V.min(0)
    assert np.all(size >= 60.0) and np.all(size <= 200.0), size
    assert m.vertex_colors is not None and m.vertex_colors.dtype == np.uint8
    assert m.vertex_colors.shape == (len(V), 3)
    assert m.vertex_normals is not None and m.vertex_normals.shape == (len(V), 3)


@pytest.mark.parametrize("name", IDS)
def test_closed_and_outward(name):
    """Closed, consistently wound, positive volume, and vertex normals point out of the solid."""
    trimesh = pytest.importorskip("trimesh")
    m, _ = BY_NAME[name]
    tm = trimesh.Trimesh(m.vertices, m.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.volume > 0
    N = m.vertex_normals
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-6)
    # Vertex normals agree with the (outward) face normals around them.
    fn = np.asarray(tm.face_normals)
    dots = np.einsum("fc,fkc->fk", fn, N[m.faces])
    assert (dots > 0).mean() > 0.995 and dots.mean() > 0.8
    # Per closed shell: 0.3 mm along the normal is outside the shell, 0.3 mm against it inside.
    ncomp, lab = components(m)
    ok = np.zeros(len(m.vertices), dtype=bool)
    for k in range(ncomp):
        vid = np.flatnonzero(lab == k)
        fmask = np.isin(m.faces[:, 0], vid)
        scene = make_scene(m.vertices, m.faces[fmask])
        V, n = m.vertices[vid], N[vid]
        out = scene.compute_occupancy(o3d.core.Tensor((V + 0.3 * n).astype(np.float32))).numpy()
        inn = scene.compute_occupancy(o3d.core.Tensor((V - 0.3 * n).astype(np.float32))).numpy()
        ok[vid] = (out == 0) & (inn == 1)
    assert ok.mean() > 0.99, ok.mean()


@pytest.mark.parametrize("name", ["box", "can"])
def test_convex_objects_normals_point_away_from_centroid(name):
    m, _ = BY_NAME[name]
    d = np.einsum("ij,ij->i", m.vertex_normals, m.vertices - m.vertices.mean(0))
    assert np.all(d > 0)


def test_mug_is_two_closed_shells():
    m, _ = BY_NAME["mug"]
    ncomp, _ = components(m)
    assert ncomp == 2


# --------------------------------------------------------------------------------------------- colours


@pytest.mark.parametrize("name", ["drill", "can"])
def test_textured_objects_have_patterns(name):
    m, _ = BY_NAME[name]
    C = m.vertex_colors.astype(np.float64)
    assert len(np.unique(m.vertex_colors, axis=0)) >= 10
    assert C.std(axis=0).min() > 20
    # Patterns need small faces: median edge 2.5..5 mm.
    e = np.linalg.norm(m.vertices[m.faces[:, [1, 2, 0]]] - m.vertices[m.faces], axis=2).ravel()
    assert 2.5 <= np.median(e) <= 5.0


def test_drill_sides_look_different():
    """The flat faces seen from +-x, +-y, +-z have clearly different colour histograms."""
    m, _ = BY_NAME["drill"]
    C, N = m.vertex_colors.astype(np.int64), m.vertex_normals
    hists = []
    for axis in range(3):
        for sgn in (1, -1):
            sel = sgn * N[:, axis] > 0.99  # vertices on flat faces looking along +-axis
            assert sel.sum() > 50
            q = C[sel] // 64  # 4 x 4 x 4 colour bins
            hists.append(np.bincount(q[:, 0] * 16 + q[:, 1] * 4 + q[:, 2], minlength=64) / sel.sum())
    H = np.array(hists)
    tv = 0.5 * np.abs(H[:, None] - H[None]).sum(-1)  # total-variation distance
    assert tv[np.triu_indices(6, 1)].min() > 0.3, np.round(tv, 2)


def test_can_quadrants_look_different():
    m, _ = BY_NAME["can"]
    V, C = m.vertices, m.vertex_colors.astype(np.float64)
    r = np.hypot(V[:, 0], V[:, 1])
    side = (r > r.max() - 1e-6) & (np.abs(V[:, 2]) < 40)
    phi = np.degrees(np.arctan2(V[:, 1], V[:, 0])) % 360
    means = np.array([C[side & (phi >= a) & (phi < a + 90)].mean(0) for a in (0, 90, 180, 270)])
    d = np.abs(means[:, None] - means[None]).max(-1)
    assert d[np.triu_indices(4, 1)].min() > 30


# --------------------------------------------------------------------------------------------- symmetries


def test_box_discrete_symmetries_hold():
    m, s = BY_NAME["box"]
    assert len(s.discrete) == 3
    for T in s.discrete:
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(T[:3, :3]), 1)
        dmax, agree, diff = symmetry_check(m, T)
        assert dmax < SHAPE_TOL_MM
        assert agree == 1.0 and diff.max() < 1e-6  # the grid maps onto itself: exact colours


def test_bowl_continuous_symmetry_holds():
    m, s = BY_NAME["bowl"]
    assert len(s.continuous) == 1
    axis, offset = s.continuous[0]
    assert np.allclose(axis, [0, 0, 1]) and np.allclose(offset, 0)
    for ang in (0.1, 0.37, 1.0, 1.9, np.pi, 4.2, 5.9):
        T = rot4(axis, ang)
        T[:3, 3] = -T[:3, :3] @ offset + offset
        dmax, agree, diff = symmetry_check(m, T)
        assert dmax < SHAPE_TOL_MM, (ang, dmax)
        assert agree > 0.97, (ang, agree)
        assert np.median(diff) < 3


def test_can_shape_is_symmetric_but_texture_is_not():
    m, s = BY_NAME["can"]
    assert not s.is_symmetric
    for ang in (np.pi, 0.8, 2.3):
        dmax, agree, diff = symmetry_check(m, rot4([0, 0, 1], ang))
        assert dmax < SHAPE_TOL_MM  # the shape maps onto itself ...
        assert (diff > 60).mean() > 0.3, (ang, (diff > 60).mean())  # ... the colours do not


def test_label_can_is_symmetric_but_for_its_label():
    """The hard case: a rotation about the axis maps the shape onto itself and changes the colours only where the
    label goes (an 80 deg sector of the side), unlike the can, whose hue-wheel label covers the whole side."""
    m, s = BY_NAME["label_can"]
    assert not s.is_symmetric
    V, C = m.vertices, m.vertex_colors.astype(np.float64)
    phi = np.degrees(np.arctan2(V[:, 1], V[:, 0])) % 360
    body = np.abs(C - np.array([226.0, 224.0, 216.0])).max(1) < 1
    side = np.hypot(V[:, 0], V[:, 1]) > 35.0 - 1e-6
    assert body[side & (phi > 85) & (phi < 355)].all()  # off the label the side is plain
    assert not body[side & (phi < 80) & (np.abs(V[:, 2]) < 30)].any()
    for ang in (np.pi, 0.8, 2.3):
        dmax, _agree, diff = symmetry_check(m, rot4([0, 0, 1], ang))
        assert dmax < SHAPE_TOL_MM
        assert 0.05 < (diff > 60).mean() < 0.3, (ang, (diff > 60).mean())


@pytest.mark.parametrize("name", IDS)
def test_no_undeclared_symmetry_among_axis_rotations(name):
    """A 90/180/270 deg rotation about x, y or z maps shape AND colours onto themselves iff declared."""
    m, s = BY_NAME[name]
    for ax, k in CANDIDATES:
        axis = np.eye(3)[ax]
        T = rot4(axis, k * np.pi / 2)
        T[np.abs(T) < 1e-12] = 0.0
        T = np.round(T, 12)
        dmax, agree, _ = symmetry_check(m, T)
        is_sym = dmax < SHAPE_TOL_MM and agree > 0.97
        assert is_sym == declared_contains(s, T), (name, ax, k, dmax, agree)


# --------------------------------------------------------------------------------------------- thin part


def test_mug_handle_is_thin():
    """The handle's cross-section in the horizontal plane through its outermost point.

    Slice the mesh with z = z(vertex of max x).  The handle is the part of the section within
    20 mm of max x (the body surface lies 22.5 mm inside the handle's inner edge, so nothing else
    is there).  Its extent along x is the handle thickness, along y its width; both < 15 mm.  The
    rest of the section (the body) ends > 15 mm before the handle starts: the finger hole.
    (The plane is put 0.25 mm above that vertex so it does not run through vertices.)
    """
    trimesh = pytest.importorskip("trimesh")
    m, _ = BY_NAME["mug"]
    V = m.vertices
    xmax = V[:, 0].max()
    z0 = V[np.argmax(V[:, 0]), 2] + 0.25
    tm = trimesh.Trimesh(V, m.faces, process=False)
    sec = tm.section(plane_origin=[0, 0, z0], plane_normal=[0, 0, 1])
    assert sec is not None
    P = np.asarray(sec.vertices)
    hand = P[P[:, 0] > xmax - 20]
    assert len(hand) >= 8
    thickness = np.ptp(hand[:, 0])
    width = np.ptp(hand[:, 1])
    assert 3 < thickness < 15, thickness
    assert 3 < width < 15, width
    body = P[P[:, 0] <= xmax - 20]
    assert len(body) > 0 and hand[:, 0].min() - body[:, 0].max() > 15  # finger gap


# --------------------------------------------------------------------------------------------- model info


@pytest.mark.parametrize("name", IDS)
def test_model_info(name):
    m, s = BY_NAME[name]
    info = compute_model_info(m, s)
    assert info.obj_id == m.obj_id
    assert info.diameter == pytest.approx(brute_diameter(m.vertices), abs=1e-9)
    assert np.allclose(info.min_xyz, m.vertices.min(0))
    assert np.allclose(info.size_xyz, m.vertices.max(0) - m.vertices.min(0))
    j = model_info_to_json(info)
    json.dumps(j)
    for k in ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
        assert type(j[k]) is float
    assert j["diameter"] == info.diameter and j["size_y"] == float(info.size_xyz[1])
    if len(s.discrete):
        assert len(j["symmetries_discrete"]) == len(s.discrete)
        for flat, T in zip(j["symmetries_discrete"], s.discrete):
            assert len(flat) == 16 and all(type(v) is float for v in flat)
            assert np.array_equal(np.array(flat).reshape(4, 4), T)  # row-major
    else:
        assert "symmetries_discrete" not in j
    if len(s.continuous):
        (entry,) = j["symmetries_continuous"]
        assert set(entry) == {"axis", "offset"}
        assert entry["axis"] == [0.0, 0.0, 1.0] and entry["offset"] == [0.0, 0.0, 0.0]
        assert all(type(v) is float for v in entry["axis"] + entry["offset"])
    else:
        assert "symmetries_continuous" not in j


def test_box_symmetries_json_values():
    m, s = BY_NAME["box"]
    j = model_info_to_json(compute_model_info(m, s))
    expect = [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1],
              [-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1],
              [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
    assert sorted(j["symmetries_discrete"]) == sorted([[float(v) for v in e] for e in expect])


# --------------------------------------------------------------------------------------------- PLY


@pytest.mark.parametrize("name", ["drill", "mug", "bunny"])
def test_ply_round_trip(tmp_path, name):
    trimesh = pytest.importorskip("trimesh")
    m, _ = BY_NAME[name]
    path = tmp_path / "models" / f"obj_{m.obj_id:06d}.ply"
    save_ply(m, path)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left behind
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    head = head.decode("ascii")
    assert "format binary_little_endian 1.0" in head
    props = [ln.split()[-1] for ln in head.splitlines() if ln.startswith("property") and "list" not in ln]
    assert props == ["x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"]
    assert "property list uchar int vertex_indices" in head
    # Parse the vertex block ourselves to check normals too.
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vert = np.frombuffer(body[: vdt.itemsize * len(m.vertices)], dtype=vdt)
    assert np.allclose(np.stack([vert["nx"], vert["ny"], vert["nz"]], 1), m.vertex_normals, atol=1e-6)
    assert len(body) == vdt.itemsize * len(m.vertices) + 13 * len(m.faces)
    tm = trimesh.load(str(path), process=False)
    assert np.allclose(tm.vertices, m.vertices, atol=1e-4)
    assert np.array_equal(np.asarray(tm.faces), m.faces)
    assert np.array_equal(np.asarray(tm.visual.vertex_colors)[:, :3], m.vertex_colors)


def test_save_ply_overwrites_atomically(tmp_path):
    m, _ = BY_NAME["box"]
    path = tmp_path / "obj.ply"
    path.write_bytes(b"old")
    save_ply(m, str(path))
    assert path.read_bytes().startswith(b"ply\n")
    assert [p.name for p in tmp_path.iterdir()] == ["obj.ply"]


# --------------------------------------------------------------------------------------------- determinism, cache


def test_deterministic_built_once_and_cache_safe():
    np_state = np.random.get_state()[1].copy()
    py_state = random.getstate()
    objmod._cached.cache_clear()
    a = builtin_objects()
    assert objmod._cached.cache_info().misses == len(a)
    assert np.array_equal(np.random.get_state()[1], np_state) and random.getstate() == py_state
    # Callers get copies: vandalising them changes nothing for the next caller.
    a[0][0].vertices[:] = 0.0
    a[0][0].vertex_colors[:] = 0
    a[2][1].discrete[:] = 0.0
    b = builtin_objects()
    # built once: the second call is served from the cache (a copy of it)
    assert objmod._cached.cache_info().misses == len(a) and objmod._cached.cache_info().hits >= len(a)
    for (m1, s1), (m2, s2) in zip(OBJS, b):
        assert np.array_equal(m1.vertices, m2.vertices)
        assert np.array_equal(m1.faces, m2.faces)
        assert np.array_equal(m1.vertex_colors, m2.vertex_colors)
        assert np.array_equal(m1.vertex_normals, m2.vertex_normals)
        assert np.array_equal(s1.discrete, s2.discrete)
        assert len(s1.continuous) == len(s2.continuous)
