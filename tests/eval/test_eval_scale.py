"""Evaluation at scale: the per-GT VSD kernel, the batched depth renders and ``workers > 1`` give the same numbers, bit
for bit, as the per-estimate reference path (``metrics.vsd``, ``Renderer.render_depth``, one process)."""

import math

import numpy as np
import pytest

from flose.cli import main
from flose.conventions import VSD_DELTA_MM, VSD_TAUS
from flose.eval import metrics as M
from flose.eval import metrics_batch as MB
from flose.eval import vsd as V
from flose.eval.evaluate import BOP_RENDER_PIXEL_OFFSET, evaluate_results
from flose.geometry.camera import sphere_bbox
from flose.geometry.render import Renderer
from flose.geometry.rigid import axis_angle_to_R
from flose.io.bop import BopDataset
from tests.eval.test_metrics_vectors import _K, _pose, _vectors
from tests.helpers.paths import TEST_DATA

DATASET = TEST_DATA / "bop_metrics_dataset"


def _crop(d, pad=3):
    """(crop, (x0, y0)) of the non-zero part of d with a margin that may stick out of the image on the top left."""
    ys, xs = np.nonzero(d > 0)
    if not len(ys):
        return np.zeros((3, 3), np.float32), (7, 7)
    x0, y0 = xs.min() - pad, ys.min() - pad
    out = np.zeros((ys.max() - y0 + pad + 1, xs.max() - x0 + pad + 1), np.float32)
    src = d[max(0, y0):, max(0, x0):][: out.shape[0] - max(0, -y0), : out.shape[1] - max(0, -x0)]
    out[max(0, -y0):max(0, -y0) + src.shape[0], max(0, -x0):max(0, -x0) + src.shape[1]] = src
    return out, (int(x0), int(y0))


@pytest.mark.parametrize("name", ["committed", "shared"])
@pytest.mark.parametrize("cost", ["step", "tlinear"])
def test_vsd_against_gt_equals_vsd_per_estimate(name, cost):
    """On every case with renders: the estimate, the GT itself, shifted copies and an empty render, against the GT."""
    vec = _vectors(name)
    for c in vec.image_cases:
        d_test = vec.depth(c["depth_file"], c["depth_scale"])
        d_gt, d_est = vec.depth(c["render_gt_file"]), vec.depth(c["render_est_file"])
        K, diameter = _K(c), vec.models_info[c["obj_id"]]["diameter"]
        moved = np.roll(d_gt, -14, axis=0)
        cands = [d_est, d_gt, np.roll(d_est, 9, axis=1), moved + np.float32(20) * (moved > 0), np.zeros_like(d_gt)]
        assert all(d.dtype == np.float32 for d in cands)  # as renders are
        part = V.test_dist(d_test, K, (5, 3, d_test.shape[1] - 2, d_test.shape[0] - 4))  # a part: the rest ignored
        np.testing.assert_array_equal(part[0], V.image_dist(d_test, K)[3:-4, 5:-2])
        for gt_render, dist_test in ((d_gt, V.image_dist(d_test, K)), (np.zeros_like(d_gt), V.image_dist(d_test, K)),
                                     (d_gt, part)):
            if dist_test is part:  # the reference sees the same part of the image
                x0, y0 = part[1]
                ref_win = (slice(y0, y0 + part[0].shape[0]), slice(x0, x0 + part[0].shape[1]))
            else:
                ref_win = (slice(None), slice(None))
            st = V.gt_state(_crop(gt_render), dist_test, K, VSD_DELTA_MM)
            got = V.vsd_against_gt(st, [_crop(d) for d in cands] + [None], dist_test, K, VSD_DELTA_MM, VSD_TAUS,
                                   diameter, cost=cost)
            off = (ref_win[1].start or 0, ref_win[0].start or 0)
            for b, d in enumerate(cands + [np.zeros_like(d_gt)]):
                ref = M.vsd_from_depths(d[ref_win], gt_render[ref_win], d_test[ref_win], K, VSD_DELTA_MM, VSD_TAUS,
                                        diameter, cost=cost, offset=off)
                assert got[b].tolist() == ref, (c["case_id"], b)


def test_batched_tight_window_renders_equal_render_depth():
    """render_depth_batch over render_window == render_depth over the projected sphere's window, pixel for pixel
    (and the tight window holds the whole silhouette: no depth outside it)."""
    vec = _vectors("committed")
    ds = BopDataset(DATASET, models_dir="models_eval")
    rend = Renderer([ds.model(o) for o in (1, 2, 3)])
    rng = np.random.default_rng(1)
    for c in vec.model_cases[::4]:
        o, K = c["obj_id"], _K(c)
        pts = ds.model(o).vertices
        radius, hull = float(np.linalg.norm(pts, axis=1).max()), MB.mssd_support_points(pts)
        Rg, tg = _pose(c, "gt")
        poses = [(Rg, tg)] + [(axis_angle_to_R(rng.normal(size=3), rng.uniform(0, np.pi)) @ Rg,
                               tg + rng.normal(size=3) * 40) for _ in range(5)]
        wins = V.render_windows(K, [p[0] for p in poses], [p[1] for p in poses], hull, radius, c["width"], c["height"])
        keep = [i for i, w in enumerate(wins) if w is not None]
        got = rend.render_depth_batch(o, [poses[i][0] for i in keep], [poses[i][1] for i in keep], K,
                                      [wins[i] for i in keep], pixel_offset=BOP_RENDER_PIXEL_OFFSET)
        for i, d in zip(keep, got):
            R, t = poses[i]
            sw = sphere_bbox(t, radius, K, c["width"], c["height"])
            ref = rend.render_depth(o, R, t, K, c["width"], c["height"], window=sw, pixel_offset=BOP_RENDER_PIXEL_OFFSET)
            full = np.zeros((c["height"], c["width"]), np.float32)
            full[sw[1]:sw[3], sw[0]:sw[2]] = ref
            x0, y0, x1, y1 = wins[i]
            assert np.array_equal(full[y0:y1, x0:x1], d)
            full[y0:y1, x0:x1] = 0
            assert not full.any(), "silhouette outside the tight window"


def _perturbed(root, per=3, seed=0):
    ds = BopDataset(root, models_dir="models_eval")
    rng = np.random.default_rng(seed)
    from flose.types import Estimate

    ests = []
    for t in ds.targets("test"):
        for g in ds.scene_gt("test", t.scene_id)[t.im_id]:
            if g.obj_id != t.obj_id:
                continue
            for _ in range(per):
                R = axis_angle_to_R(rng.normal(size=3), np.radians(rng.uniform(0, 15))) @ g.R
                ests.append(Estimate(t.scene_id, t.im_id, g.obj_id, float(rng.random()), R,
                                     g.t + rng.normal(size=3) * 8, 1.0))
    return ests


def test_workers_give_identical_scores_and_errors():
    ests = _perturbed(DATASET)
    one = evaluate_results(DATASET, "test", ests, progress=False, return_details=True, n_top=0)
    two = evaluate_results(DATASET, "test", ests, progress=False, return_details=True, n_top=0, workers=2)
    assert one == two  # every score and every raw error (inf == inf)
    assert len(one["details"]) == len(ests) and any(math.isinf(d["mssd"]) or d["vsd"][0] < 1 for d in one["details"])


def test_workers_below_one_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="workers must be >= 1"):
        evaluate_results(DATASET, "test", [], progress=False, workers=0)
    rc = main(["evaluate", "--dataset", str(DATASET), "--results", str(DATASET / "results" / "vectors_bop-test.csv"),
               "--workers", "0"])
    assert rc == 2
    assert "--workers 0 is below 1" in capsys.readouterr().err
