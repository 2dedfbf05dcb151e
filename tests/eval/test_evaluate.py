"""Dataset-level evaluation against the official toolkit's numbers (../shared/testvectors)."""

import json

import numpy as np
import pytest

from tests.helpers.paths import shared_path
from flose.io.bop import BopDataset, read_results_csv, write_results_csv
from flose.io.files import read_depth
from flose.types import Estimate
from flose.eval.evaluate import BOP_RENDER_PIXEL_OFFSET, evaluate_results
from flose.geometry.camera import sphere_bbox
from flose.geometry.render import Renderer
from flose.eval import metrics
from flose.conventions import VSD_TAUS


def test_reproduces_official_scores():
    root = shared_path("testvectors", "bop_metrics_dataset")
    exp = json.load(open(root / "expected_scores.json"))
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


def test_vsd_with_our_renderer_matches_toolkit_per_case():
    root = shared_path("testvectors", "bop_metrics")
    cases = json.load(open(root / "cases.json"))
    ds = BopDataset(root.parent / "bop_metrics_dataset")
    info = ds.models_info
    rend = Renderer([ds.model(o) for o in ds.obj_ids()])
    radius = {o: float(np.linalg.norm(ds.model(o).vertices, axis=1).max()) for o in ds.obj_ids()}
    worst = {0.5: 0.0, 0.0: 0.0}
    for c in cases:
        if not c["expected"]["sphere_projections_overlap"]:
            continue
        K = np.array(c["K"]).reshape(3, 3)
        depth = read_depth(root / c["depth_file"], c["depth_scale"])
        o = c["obj_id"]
        for off in worst:
            def rd(R, t, off=off):
                win = sphere_bbox(np.asarray(t), radius[o], K, c["width"], c["height"])
                d = rend.render_depth(o, R, t, K, c["width"], c["height"], window=win, pixel_offset=off)
                return d, win[:2]
            v = metrics.vsd(np.reshape(c["R_est"], (3, 3)), c["t_est"], np.reshape(c["R_gt"], (3, 3)), c["t_gt"], depth, K,
                            15.0, VSD_TAUS, info[o].diameter, rd)
            worst[off] = max(worst[off], float(np.abs(np.array(v) - c["expected"]["vsd"]).max()))
    # the toolkit's OpenGL renderer samples (x+0.5, y+0.5): that is the offset evaluation uses
    assert BOP_RENDER_PIXEL_OFFSET == 0.5
    assert worst[0.5] < 0.01, worst
    assert worst[0.0] > worst[0.5]  # sampling at the other convention is measurably worse


def test_bad_ids_and_selection(tmp_path):
    root = shared_path("testvectors", "bop_metrics_dataset")
    ests = read_results_csv(root / "results" / "vectors_bop-test.csv")
    # a second, lower-scored wrong estimate for every target is ignored (inst_count = 1, top by score)
    rng = np.random.default_rng(0)
    extra = [Estimate(e.scene_id, e.im_id, e.obj_id, e.score - 1.0, e.R, e.t + 500.0, e.time) for e in ests]
    # estimates for an object that is not a target are ignored and counted
    alien = [Estimate(ests[0].scene_id, ests[0].im_id, 99, 1.0, np.eye(3), np.array([0, 0, 500.0]), ests[0].time)]
    s = evaluate_results(root, "test", ests + extra + alien, progress=False, vsd=False)
    s0 = evaluate_results(root, "test", ests, progress=False, vsd=False)
    assert s["bop19_average_recall_mssd"] == s0["bop19_average_recall_mssd"]
    assert s["unknown_estimates"] == 1
    # if the wrong copies score higher, they win the selection and recall drops
    worse = [Estimate(e.scene_id, e.im_id, e.obj_id, e.score + 1.0, e.R, e.t + 500.0, e.time) for e in ests]
    s2 = evaluate_results(root, "test", ests + worse, progress=False, vsd=False)
    assert s2["bop19_average_recall_mssd"] == 0.0
    # no estimates at all: recall 0, nothing crashes
    s3 = evaluate_results(root, "test", [], progress=False, vsd=False)
    assert s3["bop19_average_recall"] == 0.0 and s3["num_targets"] == 80


def test_images_subset_scores_only_those_targets():
    root = shared_path("testvectors", "bop_metrics_dataset")
    ests = read_results_csv(root / "results" / "vectors_bop-test.csv")
    ims = sorted({(e.scene_id, e.im_id) for e in ests})
    half = set(ims[: len(ims) // 2])
    keep = [e for e in ests if (e.scene_id, e.im_id) in half]
    full = evaluate_results(root, "test", keep, progress=False, vsd=False)
    sub = evaluate_results(root, "test", keep, progress=False, vsd=False, images=half)
    n_sub = sum(1 for t in BopDataset(root).targets("test") if (t.scene_id, t.im_id) in half)
    assert sub["num_targets"] == n_sub < full["num_targets"] == 80
    # the same estimates over fewer targets: the missing images no longer count as misses
    assert sub["bop19_average_recall_mssd"] == pytest.approx(full["bop19_average_recall_mssd"] * 80 / n_sub, rel=1e-9)
    assert sub["bop19_average_recall_mssd"] > full["bop19_average_recall_mssd"]
