"""BOP 2019 metrics against the toolkit test vectors.

Every test reads the copy committed in ``tests/data/bop_metrics`` (all 80 cases of ``cases.json`` and
``aggregate.json``; the models of objects 1-3; depth and renders of 16 cases, see ``tests/data/README.md``), so
none of them skips. Tests that need models or images also run on the full set in
``../shared/testvectors/bop_metrics`` when it is present.

The vectors' README states the tolerances: MSSD/MSPD 1e-6, VSD from the stored renders 1e-9,
aggregation exact.
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest

from flose.conventions import MSSD_CORRECT_TH, VSD_DELTA_MM, VSD_TAUS
from flose.types import Estimate, Symmetries, Target
from flose.errors import FloseInputError
from flose.eval import metrics as M
from flose.eval import metrics_batch as MB
from flose.eval.bop19 import EstimateRecord, GTRecord, compute_scores, select_top_estimates, valid_gts
from flose.eval.pose_errors import PoseErrors, calc_pose_errors, calc_pose_errors_batch
from flose.geometry.symmetry import parse_symmetries, symmetries_to_json, symmetry_transformations
from tests.helpers.paths import SHARED, TEST_DATA

SOURCES = {"committed": TEST_DATA / "bop_metrics", "shared": SHARED / "testvectors" / "bop_metrics"}
# How many cases each copy can check: (with a model: MSSD/MSPD, with depth + renders: VSD).
COUNTS = {"committed": (60, 16), "shared": (80, 80)}


# ----------------------------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------------------------
class Vectors:
    """One copy of the vectors: the committed subset or the full shared set."""

    def __init__(self, name: str):
        self.name, self.root = name, SOURCES[name]

    @functools.cached_property
    def cases(self) -> list[dict]:
        return json.loads((self.root / "cases.json").read_text())

    @functools.cached_property
    def aggregate(self) -> dict:
        return json.loads((self.root / "aggregate.json").read_text())

    @functools.cached_property
    def models_info(self) -> dict[int, dict]:
        return {int(k): v for k, v in json.loads((self.root / "models_info.json").read_text()).items()}

    @functools.cached_property
    def obj_ids_with_models(self) -> list[int]:
        return [o for o in sorted(self.models_info) if (self.root / "models" / f"obj_{o:06d}.ply").is_file()]

    @functools.cached_property
    def model_cases(self) -> list[dict]:
        """Cases whose model is here (MSSD, MSPD); the count is pinned by COUNTS so none go missing silently."""
        out = [c for c in self.cases if c["obj_id"] in self.obj_ids_with_models]
        assert len(out) == COUNTS[self.name][0], (self.name, len(out))
        return out

    @functools.cached_property
    def image_cases(self) -> list[dict]:
        """Cases whose model, depth and both renders are here (VSD)."""
        out = [c for c in self.model_cases
               if all((self.root / c[k]).is_file() for k in ("depth_file", "render_gt_file", "render_est_file"))]
        assert len(out) == COUNTS[self.name][1], (self.name, len(out))
        return out

    @functools.lru_cache(maxsize=None)
    def pts(self, obj_id: int) -> np.ndarray:
        trimesh = pytest.importorskip("trimesh")
        mesh = trimesh.load(self.root / "models" / f"obj_{obj_id:06d}.ply", process=False)
        return np.asarray(mesh.vertices, dtype=np.float64)

    def depth(self, rel: str, scale: float = 0.1) -> np.ndarray:
        """As the toolkit: float32(png) * depth_scale, float32 mm."""
        from PIL import Image

        d = np.array(Image.open(self.root / rel)).astype(np.float32)
        d *= scale
        return d


@functools.lru_cache(maxsize=None)
def _vectors(name: str) -> Vectors:
    root = SOURCES[name]
    if not (root / "cases.json").is_file():
        if name == "committed":
            raise FileNotFoundError(f"the committed test vectors are missing: {root}")
        pytest.skip(f"full BOP metric test vectors not found at {root} (the committed subset was checked)")
    return Vectors(name)


@pytest.fixture(params=["committed", "shared"])
def vec(request) -> Vectors:
    """The committed subset (always) and the full shared set (when present)."""
    return _vectors(request.param)


# for a test whose run on the full shared set takes over ~5 s
SHARED_SLOW = pytest.mark.parametrize("vec", ["committed", pytest.param("shared", marks=pytest.mark.slow)], indirect=True)


def committed() -> Vectors:
    return _vectors("committed")


@functools.lru_cache(maxsize=None)
def _syms(obj_id: int):
    # models_info.json is the same file in both copies
    return symmetry_transformations(parse_symmetries(committed().models_info[obj_id]), 0.01)


def _pose(case, which):
    return np.array(case[f"R_{which}"], dtype=np.float64).reshape(3, 3), np.array(case[f"t_{which}"], dtype=np.float64)


def _K(case):
    return np.array(case["K"], dtype=np.float64).reshape(3, 3)


def test_committed_subset_is_a_copy_of_the_shared_vectors():
    """The committed files are byte copies of the shared ones (when those are present)."""
    sub = committed().root
    full = _vectors("shared").root
    files = [p for p in sub.rglob("*") if p.is_file()]
    assert len(files) == 3 + 3 + 3 * 16
    for p in files:
        assert p.read_bytes() == (full / p.relative_to(sub)).read_bytes(), p


# ----------------------------------------------------------------------------------------------
# Symmetries
# ----------------------------------------------------------------------------------------------
def test_symmetry_counts_and_structure():
    counts = {o: len(_syms(o)[0]) for o in (1, 2, 3, 4)}
    assert counts == {1: 1, 2: 4, 3: 630, 4: 1}
    for o in (1, 2, 3, 4):
        Rs, ts = _syms(o)
        assert Rs.dtype == np.float64 and ts.dtype == np.float64
        assert Rs.shape == (counts[o], 3, 3) and ts.shape == (counts[o], 3)
        np.testing.assert_array_equal(Rs[0], np.eye(3))
        np.testing.assert_array_equal(ts[0], np.zeros(3))
        # All are rigid transforms.
        np.testing.assert_allclose(np.einsum("sij,skj->sik", Rs, Rs), np.broadcast_to(np.eye(3), Rs.shape), atol=1e-12)

    # Object 3: 315 continuous steps about z through (4, -3, 0), composed with the flip.
    Rs, ts = _syms(3)
    n = math.ceil(math.pi / 0.01)
    assert n == 315
    offset = np.array([4.0, -3.0, 0.0])
    for i in (1, 100, 314):
        a = i * 2 * math.pi / n
        Rc = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        tc = offset - Rc @ offset
        np.testing.assert_allclose(Rs[i], Rc, atol=1e-15)
        np.testing.assert_allclose(ts[i], tc, atol=1e-12)
        Rd = np.diag([1.0, -1.0, -1.0])
        td = np.array([0.0, -6.0, 8.0])
        np.testing.assert_allclose(Rs[n + i], Rc @ Rd, atol=1e-15)
        np.testing.assert_allclose(ts[n + i], Rc @ td + tc, atol=1e-12)
    # Every transform maps the model's vertex set onto itself (within the discretisation).
    pts = committed().pts(3)
    from scipy.spatial import cKDTree

    tree = cKDTree(pts)
    for s in (0, n, n + 7):
        moved = pts @ Rs[s].T + ts[s]
        # the 7th step of 2pi/315 is not a multiple of the 64-gon's step; only check exact ones
        if s in (0, n):
            assert tree.query(moved)[0].max() < 1e-4


def test_parse_symmetries_roundtrip_and_errors(tmp_path):
    entry = {
        "diameter": 100.0,
        "symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, -6, 0, 0, -1, 8, 0, 0, 0, 1]],
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [4.0, -3.0, 0]}],
    }
    sym = parse_symmetries(entry)
    assert sym.is_symmetric
    assert sym.discrete.shape == (1, 4, 4)
    assert len(sym.continuous) == 1
    back = symmetries_to_json(sym)
    assert back["symmetries_discrete"] == [[float(v) for v in entry["symmetries_discrete"][0]]]
    assert back["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [4.0, -3.0, 0.0]}]
    assert parse_symmetries(back).discrete.tolist() == sym.discrete.tolist()
    assert symmetries_to_json(parse_symmetries({"diameter": 1.0})) == {}
    assert len(symmetry_transformations(Symmetries())[0]) == 1
    # Offset defaults to zero.
    assert parse_symmetries({"symmetries_continuous": [{"axis": [1, 0, 0]}]}).continuous[0][1].tolist() == [0, 0, 0]

    path = tmp_path / "models_info.json"
    bad = [
        ({"symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0]]}, "16 numbers"),
        ({"symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 5, 0, 0, 1]]}, "bottom row"),
        ({"symmetries_discrete": [[2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}, "not a rotation"),
        ({"symmetries_discrete": [["a"] * 16]}, "non-number"),
        ({"symmetries_discrete": "nope"}, "list"),
        ({"symmetries_continuous": [{"axis": [0, 0, 0], "offset": [0, 0, 0]}]}, "zero vector"),
        ({"symmetries_continuous": [{"axis": [0, 1], "offset": [0, 0, 0]}]}, "3 numbers"),
        ({"symmetries_continuous": [{"offset": [0, 0, 0]}]}, "axis"),
        ({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, float("nan"), 0]}]}, "non-finite"),
    ]
    for e, msg in bad:
        with pytest.raises(FloseInputError) as ei:
            parse_symmetries(e, path)
        assert msg in str(ei.value)
        assert str(path) in str(ei.value)
        assert "\n" not in str(ei.value)


# ----------------------------------------------------------------------------------------------
# MSSD / MSPD
# ----------------------------------------------------------------------------------------------
@SHARED_SLOW
def test_mssd_mspd_all_cases(vec):
    # One case at a time: all 80 in the shared set; in the committed one those of objects 1 and 2 with images and
    # object 3's two symmetric ones (its 630 symmetries make the scalar path ~0.5 s a case). Then batched over
    # every case with a model (60 committed, 80 shared).
    cases = vec.model_cases
    obj3 = [c for c in vec.image_cases if c["obj_id"] == 3]
    one_by_one = vec.image_cases if vec.name == "shared" else [c for c in vec.image_cases if c["obj_id"] != 3] + obj3[:2]
    assert vec.name == "shared" or [c["category"] for c in obj3[:2]] == ["sym", "sym"]
    for c in one_by_one:
        o = c["obj_id"]
        Rs, ts = _syms(o)
        Re, te = _pose(c, "est")
        Rg, tg = _pose(c, "gt")
        K = _K(c)
        exp = c["expected"]
        got_mssd = M.mssd(Re, te, Rg, tg, vec.pts(o), Rs, ts)
        got_mspd = M.mspd(Re, te, Rg, tg, K, vec.pts(o), Rs, ts)
        assert got_mssd == pytest.approx(exp["mssd"], abs=1e-6, rel=1e-6), c["case_id"]
        assert got_mspd == pytest.approx(exp["mspd"], abs=1e-6, rel=1e-6), c["case_id"]

    # Batched, one GT per estimate (all cases of an object at once).
    for o in vec.obj_ids_with_models:
        cs = [c for c in cases if c["obj_id"] == o]
        Re = np.stack([_pose(c, "est")[0] for c in cs])
        te = np.stack([_pose(c, "est")[1] for c in cs])
        Rg = np.stack([_pose(c, "gt")[0] for c in cs])
        tg = np.stack([_pose(c, "gt")[1] for c in cs])
        Rs, ts = _syms(o)
        got_mssd = MB.mssd_batch(Re, te, Rg, tg, vec.pts(o), Rs, ts)
        got_mspd = MB.mspd_batch(Re, te, Rg, tg, _K(cs[0]), vec.pts(o), Rs, ts)
        np.testing.assert_allclose(got_mssd, [c["expected"]["mssd"] for c in cs], atol=1e-6, rtol=1e-6)
        np.testing.assert_allclose(got_mspd, [c["expected"]["mspd"] for c in cs], atol=1e-6, rtol=1e-6)


def _random_estimates(Rg, tg, n, rng, max_t=80.0):
    from scipy.spatial.transform import Rotation

    ang = rng.uniform(0, 1, n) ** 2 * np.pi
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dR = Rotation.from_rotvec(axes * ang[:, None]).as_matrix()
    Re = dR @ Rg
    te = tg + rng.normal(size=(n, 3)) * rng.uniform(0, max_t, (n, 1))
    return Re, te


@pytest.mark.parametrize("obj_id", [1, 2, pytest.param(3, marks=pytest.mark.slow), 4])
def test_batch_equals_scalar(obj_id):
    """Object 4's model is only in the full shared set."""
    v = committed() if obj_id in committed().obj_ids_with_models else _vectors("shared")
    rng = np.random.default_rng(obj_id)
    c = [c for c in v.cases if c["obj_id"] == obj_id][3]
    Rg, tg = _pose(c, "gt")
    K = _K(c)
    Rs, ts = _syms(obj_id)
    pts = v.pts(obj_id)
    n = 12 if obj_id == 3 else 60
    Re, te = _random_estimates(Rg, tg, n, rng)
    # Include exact symmetric estimates (error ~0) and tiny perturbations.
    s = len(Rs) // 3
    Re[0] = Rg @ Rs[s]
    te[0] = Rg @ ts[s] + tg
    Re[1] = Rg @ Rs[-1]
    te[1] = Rg @ ts[-1] + tg + 0.01
    ref_mssd = np.array([M.mssd(Re[i], te[i], Rg, tg, pts, Rs, ts) for i in range(n)])
    ref_mspd = np.array([M.mspd(Re[i], te[i], Rg, tg, K, pts, Rs, ts) for i in range(n)])
    # Shared GT.
    np.testing.assert_allclose(MB.mssd_batch(Re, te, Rg, tg, pts, Rs, ts), ref_mssd, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(MB.mspd_batch(Re, te, Rg, tg, K, pts, Rs, ts), ref_mspd, rtol=1e-10, atol=1e-9)
    # One GT per estimate (general path) and a few distinct GTs (grouped path).
    Rg_b = np.repeat(Rg[None], n, axis=0)
    tg_b = np.repeat(tg[None], n, axis=0)
    np.testing.assert_allclose(MB.mssd_batch(Re, te, Rg_b, tg_b, pts, Rs, ts), ref_mssd, rtol=1e-10, atol=1e-9)
    tg_b2 = tg_b.copy()
    tg_b2[::2] += 5.0
    ref2 = np.array([M.mspd(Re[i], te[i], Rg, tg_b2[i], K, pts, Rs, ts) for i in range(n)])
    np.testing.assert_allclose(MB.mspd_batch(Re, te, Rg_b, tg_b2, K, pts, Rs, ts), ref2, rtol=1e-10, atol=1e-9)
    # Exact symmetric estimate.
    assert ref_mssd[0] < 1e-9
    # Empty batch.
    assert MB.mssd_batch(np.zeros((0, 3, 3)), np.zeros((0, 3)), Rg, tg, pts, Rs, ts).shape == (0,)


def test_mssd_support_points_exact():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3000, 3)) * [30, 20, 10]
    hull = MB.mssd_support_points(pts)
    assert len(hull) < len(pts)
    Rs, ts = np.eye(3)[None], np.zeros((1, 3))
    Re, te = _random_estimates(np.eye(3), np.array([0, 0, 500.0]), 20, rng)
    a = MB.mssd_batch(Re, te, np.eye(3), [0, 0, 500.0], pts, Rs, ts)
    b = [M.mssd(Re[i], te[i], np.eye(3), [0, 0, 500.0], pts, Rs, ts) for i in range(20)]
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-10)
    # Flat point set: falls back to all points.
    flat = np.c_[rng.normal(size=(50, 2)), np.zeros(50)]
    assert len(MB.mssd_support_points(flat)) == 50


# ----------------------------------------------------------------------------------------------
# VSD
# ----------------------------------------------------------------------------------------------
def test_vsd_from_renders_all_cases(vec):
    info = vec.models_info
    taus = vec.aggregate["params"]["vsd_taus"]
    assert taus == VSD_TAUS
    for c in vec.image_cases:
        d_test = vec.depth(c["depth_file"], c["depth_scale"])
        d_gt = vec.depth(c["render_gt_file"])
        d_est = vec.depth(c["render_est_file"])
        diameter = info[c["obj_id"]]["diameter"]
        got = M.vsd_from_depths(d_est, d_gt, d_test, _K(c), VSD_DELTA_MM, taus, diameter)
        np.testing.assert_allclose(got, c["expected"]["vsd_from_renders"], rtol=0, atol=1e-9, err_msg=c["case_id"])

        # A crop containing both renders gives the same value.
        ys, xs = np.nonzero((d_gt > 0) | (d_est > 0))
        if len(ys):
            x0, y0 = max(0, xs.min() - 3), max(0, ys.min() - 2)
            x1, y1 = xs.max() + 4, ys.max() + 1
            crop = (slice(y0, y1), slice(x0, x1))
            got_c = M.vsd_from_depths(
                d_est[crop], d_gt[crop], d_test[crop], _K(c), VSD_DELTA_MM, taus, diameter, offset=(x0, y0)
            )
            np.testing.assert_allclose(got_c, got, rtol=0, atol=1e-12, err_msg=c["case_id"])


def test_vsd_with_render_callback(vec):
    """vsd() with the stored renders as the 'renderer', full-size and cropped returns."""
    info = vec.models_info
    for c in vec.image_cases[:: 3 if vec.name == "shared" else 1]:
        d_test = vec.depth(c["depth_file"], c["depth_scale"])
        d_gt = vec.depth(c["render_gt_file"])
        d_est = vec.depth(c["render_est_file"])
        Re, te = _pose(c, "est")
        Rg, tg = _pose(c, "gt")

        def pick(R, t):
            same_est = np.array_equal(R, Re) and np.array_equal(t, te)
            return d_est if same_est else d_gt

        def full(R, t):
            return pick(R, t)

        def cropped(R, t):
            d = pick(R, t)
            ys, xs = np.nonzero(d > 0)
            if not len(ys):
                return np.zeros((4, 4), np.float32), (10, 10)
            # A window that also sticks out of the image on the left/top.
            x0, y0 = xs.min() - 5, ys.min() - 5
            pad = np.zeros((ys.max() - y0 + 3, xs.max() - x0 + 3), np.float32)
            src = d[max(0, y0):, max(0, x0):][: pad.shape[0] - max(0, -y0), : pad.shape[1] - max(0, -x0)]
            pad[max(0, -y0):max(0, -y0) + src.shape[0], max(0, -x0):max(0, -x0) + src.shape[1]] = src
            return pad, (x0, y0)

        exp = c["expected"]["vsd_from_renders"]
        diameter = info[c["obj_id"]]["diameter"]
        for fn in (full, cropped):
            got = M.vsd(Re, te, Rg, tg, d_test, _K(c), VSD_DELTA_MM, VSD_TAUS, diameter, fn)
            np.testing.assert_allclose(got, exp, rtol=0, atol=1e-9, err_msg=f"{c['case_id']} {fn.__name__}")


def test_vsd_edge_cases():
    K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
    z = np.zeros((48, 64), np.float32)
    assert M.vsd_from_depths(z, z, z, K, 15, VSD_TAUS, 100.0) == [1.0] * 10
    d = z.copy()
    d[10:20, 10:20] = 500
    # Identical renders, test depth missing everywhere -> all visible, error 0.
    assert M.vsd_from_depths(d, d, z, K, 15, VSD_TAUS, 100.0) == [0.0] * 10
    # Shifted by 30 mm along z: normalised distance ~0.3 -> fails for tau <= 0.3.
    e = M.vsd_from_depths(d + 30 * (d > 0), d, z, K, 15, VSD_TAUS, 100.0)
    assert e[:5] == [1.0] * 5 and e[-3:] == [0.0] * 3
    # tlinear cost: min(1, distance / tau) averaged (distance ~0.3 here).
    el = M.vsd_from_depths(d + 30 * (d > 0), d, z, K, 15, VSD_TAUS, 100.0, cost="tlinear")
    np.testing.assert_allclose(el, np.minimum(1.0, 0.3 / np.array(VSD_TAUS)), rtol=2e-3)
    with pytest.raises(ValueError):
        M.vsd_from_depths(d, d, z[:5], K, 15, VSD_TAUS, 100.0)
    with pytest.raises(ValueError):
        M.vsd_from_depths(d, d, z, K, 15, VSD_TAUS, 100.0, cost="nope")
    # Renders entirely outside the image -> union empty -> 1.
    assert M.vsd(np.eye(3), [0, 0, 500], np.eye(3), [0, 0, 500], z, K, 15, VSD_TAUS, 100.0,
                 lambda R, t: (np.ones((5, 5), np.float32), (1000, 1000))) == [1.0] * 10


def test_projected_sphere_roi_contains_projection():
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    rng = np.random.default_rng(1)
    for _ in range(50):
        c = np.array([rng.uniform(-150, 150), rng.uniform(-100, 100), rng.uniform(300, 1200)])
        r = rng.uniform(10, 80)
        roi = M.projected_sphere_roi(K, c, r, 640, 480)
        pts = rng.normal(size=(2000, 3))
        pts = c + r * pts / np.linalg.norm(pts, axis=1, keepdims=True)
        uv = (pts @ K.T)[:, :2] / (pts @ K.T)[:, 2:3]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 640) & (uv[:, 1] >= 0) & (uv[:, 1] < 480)
        if roi is None:
            assert not inside.any()
            continue
        x0, y0, x1, y1 = roi
        u, v = uv[inside, 0], uv[inside, 1]
        assert (u >= x0).all() and (u < x1).all() and (v >= y0).all() and (v < y1).all()
    assert M.projected_sphere_roi(K, [0, 0, 10], 50, 640, 480) == (0, 0, 640, 480)


# ----------------------------------------------------------------------------------------------
# Shortcuts
# ----------------------------------------------------------------------------------------------
def test_shortcuts_match_expected():
    info = committed().models_info
    for c in committed().cases:
        d = info[c["obj_id"]]["diameter"]
        _, te = _pose(c, "est")
        _, tg = _pose(c, "gt")
        assert M.spheres_overlap(d, te, tg) == c["expected"]["spheres_overlap"], c["case_id"]
        assert M.sphere_projections_overlap(0.5 * d, te, tg) == c["expected"]["sphere_projections_overlap"]
    assert not M.sphere_projections_overlap(10, [0, 0, 0], [0, 0, 100])
    assert M.spheres_overlap(10, [0, 0, 0], [0, 0, 9.99])
    assert not M.spheres_overlap(10, [0, 0, 0], [0, 0, 10])


def test_calc_pose_errors_applies_shortcuts(vec):
    info = vec.models_info
    cases = vec.image_cases
    far = [c for c in cases if not c["expected"]["spheres_overlap"]]
    noproj = [c for c in cases if not c["expected"]["sphere_projections_overlap"]]
    assert far and noproj
    for c in far[:3] + noproj[:3] + cases[:3]:
        o = c["obj_id"]
        Rs, ts = _syms(o)
        Re, te = _pose(c, "est")
        Rg, tg = _pose(c, "gt")
        d_test = vec.depth(c["depth_file"], c["depth_scale"])
        d_gt = vec.depth(c["render_gt_file"])
        d_est = vec.depth(c["render_est_file"])
        calls = []

        def render(R, t):
            calls.append(1)
            return d_est if np.array_equal(t, te) and np.array_equal(R, Re) else d_gt

        pe = calc_pose_errors(Re, te, Rg, tg, pts=vec.pts(o), Rs=Rs, ts=ts, K=_K(c),
                              diameter=info[o]["diameter"], depth_test=d_test, render_depth=render)
        exp = c["expected"]
        if exp["spheres_overlap"]:
            assert pe.mssd == pytest.approx(exp["mssd"], abs=1e-6)
        else:
            assert pe.mssd == math.inf
        assert pe.mspd == pytest.approx(exp["mspd"], abs=1e-6)
        if exp["sphere_projections_overlap"]:
            np.testing.assert_allclose(pe.vsd, exp["vsd_from_renders"], atol=1e-9)
            assert calls
        else:
            assert pe.vsd == (1.0,) * 10 and not calls
    # Batch without VSD.
    c = cases[0]
    Rs, ts = _syms(c["obj_id"])
    Re, te = _pose(c, "est")
    Rg, tg = _pose(c, "gt")
    out = calc_pose_errors_batch(np.stack([Re, Re]), np.stack([te, te + [500.0, 0, 0]]), Rg, tg,
                                 pts=vec.pts(c["obj_id"]), Rs=Rs, ts=ts, K=_K(c), diameter=info[c["obj_id"]]["diameter"])
    assert out[0].vsd is None and out[1].mssd == math.inf and out[1].mspd > 100


# ----------------------------------------------------------------------------------------------
# Aggregation
# ----------------------------------------------------------------------------------------------
def _records_from_cases(shortcuts: bool):
    targets, gts, ests = [], [], []
    for c in committed().cases:
        targets.append(Target(c["scene_id"], c["im_id"], c["obj_id"], 1))
        gts.append(GTRecord(c["scene_id"], c["im_id"], 0, c["obj_id"], c["info"]["gt_visib_fract"]))
        e = c["expected"]
        mssd = e["mssd"] if (not shortcuts or e["spheres_overlap"]) else math.inf
        vsd = tuple(e["vsd"]) if (not shortcuts or e["sphere_projections_overlap"]) else (1.0,) * 10
        ests.append(EstimateRecord(c["scene_id"], c["im_id"], c["obj_id"], 0, 1.0, {0: PoseErrors(mssd, e["mspd"], vsd)}))
    return targets, gts, ests


@pytest.mark.parametrize("shortcuts", [False, True])
def test_aggregation_reproduces_aggregate_json(shortcuts):
    """All 80 cases' official errors are committed, so the official recalls and AR are checked exactly."""
    agg = committed().aggregate
    info = committed().models_info
    targets, gts, ests = _records_from_cases(shortcuts)
    s = compute_scores(targets, gts, ests, {o: v["diameter"] for o, v in info.items()}, 640)
    assert s["recall_vsd"] == agg["recall_vsd"]
    assert s["recall_mssd"] == agg["recall_mssd"]
    assert s["recall_mspd"] == agg["recall_mspd"]
    assert s["bop19_average_recall_vsd"] == agg["AR_VSD"]
    assert s["bop19_average_recall_mssd"] == agg["AR_MSSD"]
    assert s["bop19_average_recall_mspd"] == agg["AR_MSPD"]
    assert s["bop19_average_recall"] == agg["AR"]
    assert s["per_object"] == agg["per_object"]
    assert s["num_targets"] == agg["num_targets"] == 80
    assert s["num_estimates"] == 80

    # Same with the dataset-level expected file (only in the full shared set).
    exp_file = SOURCES["shared"].parent / "bop_metrics_dataset" / "expected_scores.json"
    if exp_file.is_file():
        exp = json.loads(exp_file.read_text())
        for k in ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
                  "bop19_average_recall_mspd", "per_object", "num_targets"):
            assert s[k] == exp[k]


def test_aggregation_image_width_scaling():
    info = committed().models_info
    targets, gts, ests = _records_from_cases(False)
    base = compute_scores(targets, gts, ests, {o: v["diameter"] for o, v in info.items()}, 640)
    # Width 1280: MSPD scaled by 0.5, so recalls can only grow.
    wide = compute_scores(targets, gts, ests, {o: v["diameter"] for o, v in info.items()}, {1: 1280})
    assert all(w >= b for w, b in zip(wide["recall_mspd"], base["recall_mspd"]))
    assert wide["recall_mspd"] != base["recall_mspd"]
    assert wide["recall_mssd"] == base["recall_mssd"]


def _pe(mssd):
    return PoseErrors(mssd=mssd, mspd=0.0, vsd=(0.0,) * 10)


def test_greedy_matching_two_estimates_one_instance():
    diam = {1: 100.0}
    targets = [Target(1, 0, 1, 1)]
    gts = [GTRecord(1, 0, 0, 1, 0.8)]
    # The higher-scored estimate is worse (MSSD 0.12 d) but is the only one evaluated (n_top = inst_count).
    ests = [
        EstimateRecord(1, 0, 1, 0, 0.5, {0: _pe(1.0)}),
        EstimateRecord(1, 0, 1, 1, 0.9, {0: _pe(12.0)}),
    ]
    s = compute_scores(targets, gts, ests, diam)
    assert s["num_estimates"] == 1 and s["num_targets"] == 1
    exp = [1.0 if 0.12 < th else 0.0 for th in MSSD_CORRECT_TH]
    assert s["recall_mssd"] == exp
    # Swap the scores: now the good one is picked.
    ests2 = [EstimateRecord(1, 0, 1, 0, 0.9, {0: _pe(1.0)}), EstimateRecord(1, 0, 1, 1, 0.5, {0: _pe(12.0)})]
    assert compute_scores(targets, gts, ests2, diam)["recall_mssd"] == [1.0] * 10
    # Equal scores: file order (est_id) wins.
    ests3 = [EstimateRecord(1, 0, 1, 1, 0.7, {0: _pe(1.0)}), EstimateRecord(1, 0, 1, 0, 0.7, {0: _pe(12.0)})]
    assert compute_scores(targets, gts, ests3, diam)["recall_mssd"] == exp
    # n_top = 0 evaluates both: the first (higher score) misses at tight thresholds, the second
    # then matches the still-free GT.
    s0 = compute_scores(targets, gts, ests, diam, n_top=0)
    assert s0["num_estimates"] == 2 and s0["recall_mssd"] == [1.0] * 10

    # select_top_estimates on raw estimates, with est_id = file order within (scene, im, obj).
    raw = [Estimate(1, 0, 1, 0.5, np.eye(3), np.zeros(3)), Estimate(1, 0, 1, 0.9, np.eye(3), np.zeros(3)),
           Estimate(1, 0, 2, 1.0, np.eye(3), np.zeros(3)), Estimate(1, 5, 1, 1.0, np.eye(3), np.zeros(3))]
    sel = select_top_estimates(targets, raw)
    assert [(i, e.score) for i, e in sel] == [(1, 0.9)]


def test_matching_multi_instance_and_validity():
    diam = {1: 100.0, 2: 50.0}
    # Image with three instances of object 1 (inst_count 2: the two most visible are valid) and
    # one of object 2 that is not a target.
    targets = [Target(1, 0, 1, 2)]
    gts = [
        GTRecord(1, 0, 0, 1, 0.05),  # least visible -> invalid
        GTRecord(1, 0, 1, 1, 0.9),
        GTRecord(1, 0, 2, 1, 0.5),
        GTRecord(1, 0, 3, 2, 1.0),
    ]
    valid = valid_gts(targets, gts)
    assert valid == {(1, 0, 0): False, (1, 0, 1): True, (1, 0, 2): True, (1, 0, 3): False}
    # With a visib_gt_min >= 0 the rule is a threshold instead.
    assert valid_gts(targets, gts, visib_gt_min=0.0)[(1, 0, 0)] is True
    ests = [
        # Best score: close to the invalid GT 0 and, less so, to GT 2 -> takes GT 2.
        EstimateRecord(1, 0, 1, 0, 0.9, {0: _pe(0.1), 1: _pe(40.0), 2: _pe(3.0)}),
        # Next: would prefer GT 2 (taken) -> takes GT 1 if below the threshold.
        EstimateRecord(1, 0, 1, 1, 0.8, {0: _pe(30.0), 1: _pe(8.0), 2: _pe(1.0)}),
        # Third estimate is beyond n_top = inst_count = 2 and never evaluated.
        EstimateRecord(1, 0, 1, 2, 0.1, {1: _pe(0.0)}),
    ]
    s = compute_scores(targets, gts, ests, diam)
    assert s["num_targets"] == 2 and s["num_estimates"] == 2
    # th 0.05: est0 -> GT2 (0.03); est1 -> GT1 needs 0.08 < th -> no.  th >= 0.1: both matched.
    assert s["recall_mssd"][0] == 0.5
    assert s["recall_mssd"][1:] == [1.0] * 9
    assert set(s["per_object"]) == {"1"}
    assert s["per_object"]["1"]["num_targets"] == 2
    # Reporting an object without targets gives zeros.
    s2 = compute_scores(targets, gts, ests, diam, obj_ids=[1, 2])
    assert s2["per_object"]["2"] == {"AR": 0.0, "AR_VSD": 0.0, "AR_MSSD": 0.0, "AR_MSPD": 0.0, "num_targets": 0}
    # No estimates at all -> zero recall, targets still counted.
    s3 = compute_scores(targets, gts, [], diam)
    assert s3["bop19_average_recall"] == 0.0 and s3["num_targets"] == 2
