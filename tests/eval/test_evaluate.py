"""Dataset-level evaluation against the official toolkit's numbers.

``tests/data/bop_metrics_dataset`` (committed, 16 images of objects 1-3) is always checked, per case against the
toolkit's errors in ``cases.json``; ``../shared/testvectors/bop_metrics_dataset`` (all 80 images) additionally when
present, against the toolkit's AR over all cases (``expected_scores.json``).
"""

import json
import math

import numpy as np
import pytest

from tests.helpers.paths import SHARED, TEST_DATA, shared_path
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv
from flose.io.files import read_depth
from flose.types import Estimate
from flose.eval.bop19 import EstimateRecord, GTRecord, compute_scores
from flose.eval.pose_errors import PoseErrors
from flose.eval.evaluate import BOP_RENDER_PIXEL_OFFSET, evaluate_results
from flose.geometry.camera import sphere_bbox
from flose.geometry.render import Renderer
from flose.eval import metrics
from flose.conventions import VSD_TAUS

# (dataset folder, metric vectors folder, number of targets)
SOURCES = {
    "committed": (TEST_DATA / "bop_metrics_dataset", TEST_DATA / "bop_metrics", 16),
    "shared": (SHARED / "testvectors" / "bop_metrics_dataset", SHARED / "testvectors" / "bop_metrics", 80),
}


@pytest.fixture(params=["committed", "shared"])
def source(request):
    """(dataset root, vectors root, number of targets): the committed subset always, the shared set when present."""
    root, vec, n = SOURCES[request.param]
    if request.param == "shared":
        shared_path("testvectors", "bop_metrics_dataset")
        shared_path("testvectors", "bop_metrics")
    else:
        assert (root / "test_targets_bop19.json").is_file(), f"committed test data missing: {root}"
    return root, vec, n


def _cases_by_image(vec_root):
    return {c["im_id"]: c for c in json.loads((vec_root / "cases.json").read_text())}


@pytest.mark.slow
def test_reproduces_official_scores():
    root = shared_path("testvectors", "bop_metrics_dataset")
    exp = json.loads((root / "expected_scores.json").read_text())
    s = evaluate_results(root, "test", root / "results" / "vectors_bop-test.csv", progress=False)
    assert s["num_targets"] == exp["num_targets"] == 80
    # AR_MSSD and AR_MSPD exactly; AR_VSD within the vectors' README tolerance (2e-3)
    assert s["bop19_average_recall_mssd"] == exp["bop19_average_recall_mssd"]
    assert s["bop19_average_recall_mspd"] == exp["bop19_average_recall_mspd"]
    assert abs(s["bop19_average_recall_vsd"] - exp["bop19_average_recall_vsd"]) <= 2e-3
    assert abs(s["bop19_average_recall"] - exp["bop19_average_recall"]) <= 1e-3
    for o, e in exp["per_object"].items():
        assert s["per_object"][o]["AR_MSSD"] == pytest.approx(e["AR_MSSD"], abs=1e-12)
        assert s["per_object"][o]["AR_MSPD"] == pytest.approx(e["AR_MSPD"], abs=1e-12)
        assert abs(s["per_object"][o]["AR_VSD"] - e["AR_VSD"]) <= 0.01
        assert s["per_object"][o]["num_targets"] == e["num_targets"]


def test_subset_dataset_reproduces_toolkit_errors_per_case():
    """The committed dataset subset: every stored error equals the toolkit's for that case (with the
    eval_calc_errors.py shortcuts), and the scores equal those of the toolkit's own errors."""
    root, vec, n = SOURCES["committed"]
    cases = _cases_by_image(vec)
    s = evaluate_results(root, "test", root / "results" / "vectors_bop-test.csv", progress=False, return_details=True)
    assert s["num_targets"] == len(s["details"]) == n
    assert s["unknown_estimates"] == 0
    gts, ests = [], []
    for d in s["details"]:
        c = cases[d["im_id"]]
        assert (d["obj_id"], d["scene_id"], d["gt_id"], d["est_id"]) == (c["obj_id"], c["scene_id"], 0, 0), c["case_id"]
        e = c["expected"]
        if e["spheres_overlap"]:
            assert d["mssd"] == pytest.approx(e["mssd"], abs=1e-6), c["case_id"]
        else:
            assert d["mssd"] == math.inf, c["case_id"]
        assert d["mspd"] == pytest.approx(e["mspd"], abs=1e-6), c["case_id"]
        if e["sphere_projections_overlap"]:
            # our renderer vs the toolkit's OpenGL one: within the vectors' README tolerance
            np.testing.assert_allclose(d["vsd"], e["vsd"], rtol=0, atol=0.01, err_msg=c["case_id"])
        else:
            assert d["vsd"] == [1.0] * 10, c["case_id"]
        gts.append(GTRecord(c["scene_id"], c["im_id"], 0, c["obj_id"], c["info"]["gt_visib_fract"]))
        mssd = e["mssd"] if e["spheres_overlap"] else math.inf
        vsd = tuple(e["vsd"]) if e["sphere_projections_overlap"] else (1.0,) * 10
        ests.append(EstimateRecord(c["scene_id"], c["im_id"], c["obj_id"], 0, 1.0, {0: PoseErrors(mssd, e["mspd"], vsd)}))
    # the same aggregation fed with the toolkit's errors (checked exactly against aggregate.json in
    # test_metrics_vectors) gives the same MSSD / MSPD recalls
    ds = BopDataset(root)
    ref = compute_scores(ds.targets("test"), gts, ests, {o: i.diameter for o, i in ds.models_info.items()}, 640)
    assert s["recall_mssd"] == ref["recall_mssd"]
    assert s["recall_mspd"] == ref["recall_mspd"]
    assert s["bop19_average_recall_mssd"] == ref["bop19_average_recall_mssd"]
    assert s["bop19_average_recall_mspd"] == ref["bop19_average_recall_mspd"]
    # each VSD recall flip moves AR_VSD by 1 / (100 * 16)
    assert abs(s["bop19_average_recall_vsd"] - ref["bop19_average_recall_vsd"]) <= 2 / (100 * n)
    # the cases span the range: some exact, some wrong at every threshold
    assert 0 < ref["bop19_average_recall_mssd"] < 1 and 0 < ref["bop19_average_recall_vsd"] < 1


def test_vsd_with_our_renderer_matches_toolkit_per_case(source):
    root, vec, n = source
    cases = [c for c in _cases_by_image(vec).values() if (vec / c["depth_file"]).is_file()]
    assert len(cases) == n
    ds = BopDataset(root, models_dir="models_eval")
    info = ds.models_info
    rend = Renderer([ds.model(o) for o in ds.obj_ids()])
    radius = {o: float(np.linalg.norm(ds.model(o).vertices, axis=1).max()) for o in ds.obj_ids()}
    worst = {0.5: 0.0, 0.0: 0.0}
    checked = 0
    for c in cases:
        if not c["expected"]["sphere_projections_overlap"]:
            continue
        checked += 1
        K = np.array(c["K"]).reshape(3, 3)
        depth = read_depth(vec / c["depth_file"], c["depth_scale"])
        o = c["obj_id"]
        for off in worst:
            def rd(R, t, off=off):
                win = sphere_bbox(np.asarray(t), radius[o], K, c["width"], c["height"])
                d = rend.render_depth(o, R, t, K, c["width"], c["height"], window=win, pixel_offset=off)
                return d, win[:2]
            v = metrics.vsd(np.reshape(c["R_est"], (3, 3)), c["t_est"], np.reshape(c["R_gt"], (3, 3)), c["t_gt"], depth, K,
                            15.0, VSD_TAUS, info[o].diameter, rd)
            worst[off] = max(worst[off], float(np.abs(np.array(v) - c["expected"]["vsd"]).max()))
    assert checked > n // 2
    # the toolkit's OpenGL renderer samples (x+0.5, y+0.5): that is the offset evaluation uses
    assert BOP_RENDER_PIXEL_OFFSET == 0.5
    assert worst[0.5] < 0.01, worst
    assert worst[0.0] > worst[0.5]  # sampling at the other convention is measurably worse


def test_bad_ids_and_selection(source):
    root, _, n = source
    ests = read_results_csv(root / "results" / "vectors_bop-test.csv")
    # a second, lower-scored wrong estimate for every target is ignored (inst_count = 1, top by score)
    extra = [Estimate(e.scene_id, e.im_id, e.obj_id, e.score - 1.0, e.R, e.t + 500.0, e.time) for e in ests]
    # estimates for an object that is not a target are ignored and counted
    alien = [Estimate(ests[0].scene_id, ests[0].im_id, 99, 1.0, np.eye(3), np.array([0, 0, 500.0]), ests[0].time)]
    s = evaluate_results(root, "test", ests + extra + alien, progress=False, vsd=False)
    s0 = evaluate_results(root, "test", ests, progress=False, vsd=False)
    assert s0["bop19_average_recall_mssd"] > 0
    assert s["bop19_average_recall_mssd"] == s0["bop19_average_recall_mssd"]
    assert s["unknown_estimates"] == 1
    # if the wrong copies score higher, they win the selection and recall drops
    worse = [Estimate(e.scene_id, e.im_id, e.obj_id, e.score + 1.0, e.R, e.t + 500.0, e.time) for e in ests]
    s2 = evaluate_results(root, "test", ests + worse, progress=False, vsd=False)
    assert s2["bop19_average_recall_mssd"] == 0.0
    # no estimates at all: recall 0, nothing crashes
    s3 = evaluate_results(root, "test", [], progress=False, vsd=False)
    assert s3["bop19_average_recall"] == 0.0 and s3["num_targets"] == n


def test_images_subset_scores_only_those_targets(source):
    root, _, n = source
    ests = read_results_csv(root / "results" / "vectors_bop-test.csv")
    ims = sorted({(e.scene_id, e.im_id) for e in ests})
    half = set(ims[: len(ims) // 2])
    keep = [e for e in ests if (e.scene_id, e.im_id) in half]
    full = evaluate_results(root, "test", keep, progress=False, vsd=False)
    sub = evaluate_results(root, "test", keep, progress=False, vsd=False, images=half)
    n_sub = sum(1 for t in BopDataset(root).targets("test") if (t.scene_id, t.im_id) in half)
    assert sub["num_targets"] == n_sub < full["num_targets"] == n
    # the same estimates over fewer targets: the missing images no longer count as misses
    assert sub["bop19_average_recall_mssd"] == pytest.approx(full["bop19_average_recall_mssd"] * n / n_sub, rel=1e-9)
    assert sub["bop19_average_recall_mssd"] > full["bop19_average_recall_mssd"]
