"""Inference pipeline: PoseEstimator, `flose predict` on a BOP split and on an example folder.

The learned flow of a 4-step tiny model is meaningless, so the pose *accuracy* of everything but the flow is
checked with an oracle flow (the ground truth T^r with 30 % of the rows replaced by outliers): it must give
near-perfect BOP scores, which pins down every frame, unit and inversion between lifting and the CSV.
"""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from tests.helpers.oracles import OracleProposer, Transformed
from flose.checkpoint import export_checkpoint
from flose.cli import main
from flose.config import FloseConfig
from flose.errors import FloseInputError
from flose.eval.evaluate import evaluate_results
from flose.eval.metrics import mssd
from flose.geometry.mesh import mesh_fingerprint
from flose.geometry.rigid import random_rotation, rotation_angle_deg
from flose.geometry.symmetry import symmetry_transformations
import flose.inference.selection as selection
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator
from flose.inference.dataset import predict_dataset
from flose.inference.example import load_example, predict_example, write_example
from flose.inference.stages import mask_from_box
from flose.inference.types import PoseRequest
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv
from flose.io.files import write_json, write_png
from flose.registration.verify import principal_axes, turned_poses
from flose.synth import SynthConfig, generate_dataset
from flose.training import train


def paper(**kw) -> InferenceConfig:
    """The paper's inference with some fields replaced (the tests' baseline)."""
    return InferenceConfig.preset("paper", **kw)


def oracle(run, gt, outlier_fraction=0.3, **kw) -> PoseEstimator:
    """The estimator with the flow replaced by the ground truth plus outliers."""
    return PoseEstimator(run, paper(**kw), proposer=OracleProposer(gt, outlier_fraction))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    data = root / "synth"
    generate_dataset(data, scenes=1, images_per_scene=3, seed=11, splits=("train_pbr", "test"),
                     config=SynthConfig(width=320, height=240), progress=False)
    run = root / "run"
    train(FloseConfig.preset_config("tiny"), data, "train_pbr", run, progress=False)
    return data, run


def _gt(ds):
    """request key (scene, image, object, gt) -> GT pose, for the oracle flow"""
    return {(sc, im, g.obj_id, g.gt_id): (g.R, g.t) for sc in ds.scene_ids("test")
            for im, gts in ds.scene_gt("test", sc).items() for g in gts}


def test_oracle_flow_gives_near_perfect_bop_scores(setup, tmp_path):
    data, run = setup
    ds = BopDataset(data)
    est = oracle(run, _gt(ds), steps=2)
    csv = tmp_path / "oracle_synth-test.csv"
    summary = predict_dataset(est, data, "test", csv, progress=False)
    assert summary["estimates"] > 0 and summary["failed"] == 0
    scores = evaluate_results(data, "test", csv, progress=False)
    assert scores["bop19_average_recall_mssd"] > 0.9, scores
    assert scores["bop19_average_recall"] > 0.8, scores
    # per-stage times are reported for every object
    assert set(summary["mean_seconds_per_object"]) >= {"lift", "appearance", "encoder", "flow", "solver", "total"}


def test_predict_csv_is_valid_with_one_time_per_image_and_resumes(setup, tmp_path, monkeypatch):
    data, run = setup
    ds = BopDataset(data)
    # the oracle flow: a 4-step tiny model's T_hat is often degenerate (no pose, no row), this test is about the CSV
    est = oracle(run, _gt(ds), steps=1)
    csv = tmp_path / "flose_synth-test.csv"
    s1 = predict_dataset(est, data, "test", csv, progress=False)
    rows = read_results_csv(csv)
    assert len(rows) == s1["estimates"] > 0
    by_im = {}
    for e in rows:
        by_im.setdefault((e.scene_id, e.im_id), set()).add(e.time)
        assert np.allclose(e.R @ e.R.T, np.eye(3), atol=1e-6)
    assert all(len(v) == 1 for v in by_im.values())
    assert "bop19_average_recall" in evaluate_results(data, "test", csv, progress=False)

    # an interrupted run: the partial file holds the first image; resuming must not redo it
    first = sorted(by_im)[0]
    rec = {"scene_id": first[0], "im_id": first[1], "time": 1.25,
           "rows": [{"obj_id": e.obj_id, "score": e.score, "R": e.R.reshape(9).tolist(), "t": e.t.tolist(), "status": "ok"}
                    for e in rows if (e.scene_id, e.im_id) == first]}
    csv2 = tmp_path / "resumed.csv"
    # the journal header of the first run's settings (it was deleted when its CSV was written)
    head = (tmp_path / "head.jsonl")
    calls = []
    orig = est.estimate
    monkeypatch.setattr(est, "estimate", lambda reqs, **kw: (calls.append(reqs[0].key[:2]), orig(reqs))[1])
    with pytest.raises(KeyboardInterrupt):  # a run interrupted after its first image keeps its journal
        def stop_after_first(reqs, **kw):
            if calls:
                raise KeyboardInterrupt
            calls.append(reqs[0].key[:2])
            return orig(reqs)
        monkeypatch.setattr(est, "estimate", stop_after_first)
        predict_dataset(est, data, "test", csv2, progress=False)
    journal = tmp_path / "resumed.csv.partial.jsonl"
    lines = journal.read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["flose_journal"] == 1
    head.write_text(lines[0] + "\n")
    journal.write_text(lines[0] + "\n" + json.dumps(rec) + "\n" + '{"scene_id": 0, "im_')  # a cut line
    calls = []
    monkeypatch.setattr(est, "estimate", lambda reqs, **kw: (calls.append(reqs[0].key[:2]), orig(reqs))[1])
    s2 = predict_dataset(est, data, "test", csv2, progress=False)
    assert s2["resumed_images"] == 1 and first not in calls and len(calls) == len(by_im) - 1
    rows2 = read_results_csv(csv2)
    assert len(rows2) == len(rows)
    assert {e.time for e in rows2 if (e.scene_id, e.im_id) == first} == {1.25}
    assert not (tmp_path / "resumed.csv.partial.jsonl").exists()

    # a journal made with other settings is refused, not merged
    journal.write_text(head.read_text() + json.dumps(rec) + "\n")
    other = oracle(run, _gt(ds), steps=2)
    with pytest.raises(FloseInputError, match="other settings.*config"):
        predict_dataset(other, data, "test", csv2, progress=False)
    s3 = predict_dataset(other, data, "test", csv2, progress=False, resume=False)
    assert s3["resumed_images"] == 0


def _example(data, out):
    ds = BopDataset(data)
    sc = ds.scene_ids("test")[0]
    return write_example(data, "test", sc, ds.image_ids("test", sc)[0], out)


def test_example_folder_outputs(setup, tmp_path):
    data, run = setup
    _example(data, tmp_path / "ex")
    e = predict_example(PoseEstimator(run, paper(steps=2)), tmp_path / "ex", tmp_path / "out")
    pose = json.loads((tmp_path / "out" / "pose.json").read_text())
    assert len(pose["R"]) == 9 and len(pose["t"]) == 3 and pose["units"].startswith("mm")
    assert pose["status"] in ("ok", "low_confidence", "failed") and pose["inference_config"]["steps"] == 2
    assert pose["obj_id"] == json.loads((tmp_path / "ex" / "object.json").read_text())["obj_id"]
    assert set(pose["times_s"]) >= {"flow", "solver", "total"}
    assert (tmp_path / "out" / "overlay.png").stat().st_size > 1000
    head = (tmp_path / "out" / "scene.ply").read_bytes()[:200]
    assert head.startswith(b"ply") and b"element vertex" in head
    assert np.allclose(e.R @ e.R.T, np.eye(3), atol=1e-6)
    # the CLI route, and its one-line errors
    rc = main(["predict", "--input", str(tmp_path / "ex"), "--out", str(tmp_path / "out2"), "--checkpoint", str(run),
               "--preset", "paper", "--steps", "1"])
    status = json.loads((tmp_path / "out2" / "pose.json").read_text())["status"]
    assert rc == {"ok": 0, "low_confidence": 3, "failed": 4}[status]
    assert main(["predict", "--input", str(tmp_path / "ex"), "--dataset", str(data), "--out", str(tmp_path / "x"),
                 "--checkpoint", str(run)]) == 2


def test_example_folder_bad_inputs(setup, tmp_path):
    data, _ = setup
    ex = tmp_path / "ex"
    _example(data, ex)
    cam = json.loads((ex / "camera.json").read_text())
    write_json(ex / "camera.json", {"cam_K": cam["cam_K"]})
    with pytest.raises(FloseInputError, match="depth_scale"):
        load_example(ex)
    write_json(ex / "camera.json", {**cam, "depth_scale": cam["depth_scale"] / 1000})  # depth now in metres
    with pytest.raises(FloseInputError, match="metres"):
        load_example(ex)
    write_json(ex / "camera.json", cam)
    write_png(ex / "mask.png", np.zeros((240, 320), np.uint8))
    with pytest.raises(FloseInputError, match="mask is empty"):
        load_example(ex)
    (ex / "mask.png").unlink()
    with pytest.raises(FloseInputError, match="no mask.png"):
        load_example(ex)
    write_json(ex / "inputs.json", {"box": [10, 10, 50]})
    with pytest.raises(FloseInputError, match="box"):
        load_example(ex)


def test_unseen_mesh_is_refused_clearly(setup):
    data, run = setup
    est = PoseEstimator(run, paper(steps=1))
    ds = BopDataset(data)
    m = ds.model(ds.obj_ids()[0])
    assert est.covers(m)
    other = replace(m, vertices=m.vertices * 1.1)
    assert mesh_fingerprint(other) != mesh_fingerprint(m) and not est.covers(other)
    with pytest.raises(FloseInputError, match="flose synth --models.*flose train.*allow-unseen"):
        est.prepare_object(other, 100.0)


def test_mask_from_box_keeps_the_front_object():
    depth = np.full((60, 80), 1000.0, np.float32)
    depth[20:40, 30:50] = 500.0  # object in front of a wall
    m = mask_from_box(depth, (25, 15, 30, 30), diameter=100.0)
    assert m[25, 40] and not m[16, 26] and m.sum() == 400


def test_request_without_mask_or_depth_points_fails_per_object(setup):
    data, run = setup
    ds = BopDataset(data)
    fr = ds.frame("test", ds.scene_ids("test")[0], 0)
    o = fr.gts[0].obj_id
    est = PoseEstimator(run, paper(steps=1))
    empty = np.zeros(fr.depth.shape, bool)
    reqs = [PoseRequest(fr.depth, fr.camera, ds.model(o), ds.models_info[o].diameter, rgb=fr.rgb, mask=empty, key="a")]
    out = est.estimate(reqs)
    assert out[0].status == "failed" and "empty mask" in out[0].message and out[0].score == 0.0


def test_exported_checkpoint_is_half_size_and_predicts(setup, tmp_path):
    data, run = setup
    sizes = export_checkpoint(run, tmp_path / "ck")
    assert sizes["flow.safetensors"] < 0.6 * (run / "flow.safetensors").stat().st_size
    ds = BopDataset(data)
    fr = ds.frame("test", ds.scene_ids("test")[0], 0, masks="mask_visib")
    g = max(fr.gts, key=lambda g: fr.masks_visib[g.gt_id].sum())
    req = PoseRequest(fr.depth, fr.camera, ds.model(g.obj_id), ds.models_info[g.obj_id].diameter, rgb=fr.rgb,
                      mask=fr.masks_visib[g.gt_id], key="x")
    a = PoseEstimator(run, paper(steps=2)).estimate([req])[0]
    b = PoseEstimator(tmp_path / "ck", paper(steps=2), cache_dir=tmp_path / "cache").estimate([req])[0]
    assert len(a.T_hat_mm) == len(b.T_hat_mm) > 0
    # float16 weights: the flow output moves by far less than a diameter
    assert np.median(np.linalg.norm(a.T_hat_mm - b.T_hat_mm, axis=1)) < 0.05 * req.diameter


def _flipped(gt, H):
    """All but the last of each object's H flow samples are the ground truth turned 180 deg about the model's
    x axis: rigidly consistent, so RANSAC finds a confident wrong (flipped) pose from them."""
    flip = np.diag([1.0, -1.0, -1.0])
    return Transformed(OracleProposer(gt, 0.0), lambda x, s, r, k: x @ flip.T if k % H != H - 1 else None)


def test_hypotheses_share_the_condition_and_depth_selection_rejects_flips(setup):
    data, run = setup
    ds = BopDataset(data)
    gt = _gt(ds)
    fr = ds.frame("test", ds.scene_ids("test")[0], 0, masks="mask_visib")
    reqs = []
    for g in sorted(fr.gts, key=lambda g: -fr.masks_visib[g.gt_id].sum())[:2]:
        reqs.append(PoseRequest(fr.depth, fr.camera, ds.model(g.obj_id), ds.models_info[g.obj_id].diameter, rgb=fr.rgb,
                                mask=fr.masks_visib[g.gt_id], key=(fr.scene_id, fr.im_id, g.obj_id, g.gt_id)))
    est = PoseEstimator(run, paper(steps=1, hypotheses=4, select="depth"), proposer=_flipped(gt, 4))
    calls = []
    orig = est.model.condition
    est.model.condition = lambda b, **kw: calls.append(b["q"].shape[0]) or orig(b, **kw)
    out = est.estimate(reqs)
    assert calls == [len(reqs)]  # the encoder and the conditioning ran once per object, not once per hypothesis
    for r, e in zip(reqs, out):
        R, t = gt[r.key]
        Rs, ts = symmetry_transformations(ds.models_info[r.model.obj_id].symmetries)
        err = mssd(e.R, e.t, R, t, r.model.vertices, Rs, ts) / r.diameter
        assert e.ok and err < 0.05, (r.key, err)
    with pytest.raises(FloseInputError, match="selection"):
        paper(select="best")


def _largest_request(data):
    """(dataset, GT lookup, PoseRequest of the most visible object of the first test image)."""
    ds = BopDataset(data)
    fr = ds.frame("test", ds.scene_ids("test")[0], 0, masks="mask_visib")
    g = max(fr.gts, key=lambda g: fr.masks_visib[g.gt_id].sum())
    req = PoseRequest(fr.depth, fr.camera, ds.model(g.obj_id), ds.models_info[g.obj_id].diameter, rgb=fr.rgb,
                      mask=fr.masks_visib[g.gt_id], key=(fr.scene_id, fr.im_id, g.obj_id, g.gt_id))
    return ds, _gt(ds), req


def _mssd_over_diameter(ds, gt, req, est) -> float:
    R, t = gt[req.key]
    Rs, ts = symmetry_transformations(ds.models_info[int(req.model.obj_id)].symmetries)
    return float(mssd(est.R, est.t, R, t, req.model.vertices, Rs, ts) / req.diameter)


def test_points_per_flow_sample_can_be_lowered(setup):
    """--points N: the flow and the solver see N target points (fewer than the checkpoint's N = faster), and the
    oracle pipeline stays accurate; nonsense values are refused clearly."""
    data, run = setup
    ds, gt, req = _largest_request(data)
    default = PoseEstimator(run, paper(steps=1))
    est = oracle(run, gt, steps=1, points=default.cfg.n_points // 2)
    assert est.n_points == default.cfg.n_points // 2 and default.n_points == default.cfg.n_points
    (e,) = est.estimate([req])
    assert e.T_mm.shape == (default.cfg.n_points // 2, 3) and e.T_hat_mm.shape == e.T_mm.shape
    assert e.ok and _mssd_over_diameter(ds, gt, req, e) < 0.05
    for bad in (0, 8):
        with pytest.raises(FloseInputError, match="points.*16..65536"):
            paper(points=bad)


def test_per_hypothesis_draws_condition_each_sample(setup):
    """draws='per-hypothesis': every hypothesis gets its own subsample of T and Q (one conditioning per sample);
    the oracle pipeline stays accurate and a bad value is refused."""
    data, run = setup
    ds, gt, req = _largest_request(data)
    est = oracle(run, gt, steps=1, hypotheses=3, select="depth", draws="per-hypothesis")
    seen = []
    orig_cond, orig_flow = est.model.condition, est.proposer
    est.model.condition = lambda b, **kw: seen.append(b["q"].shape[0]) or orig_cond(b, **kw)
    drawn = []
    est.proposer = lambda b, c, samples, reqs: drawn.extend(s.t for s in samples) or orig_flow(b, c, samples, reqs)
    (e,) = est.estimate([req])
    assert seen == [3] and len(drawn) == 3 and not np.allclose(drawn[0], drawn[1])  # three different subsamples
    assert e.ok and _mssd_over_diameter(ds, gt, req, e) < 0.05
    with pytest.raises(FloseInputError, match="point draws"):
        paper(draws="random")


def _turned(gt, est_for_axes):
    """Every flow sample is the ground truth turned 180 deg about the model's longest principal axis: RANSAC then
    finds a confident, wrong (turned) pose from every hypothesis; only the refinement's turns can undo it."""
    def turn(p, s, r, k):
        c, V = principal_axes(est_for_axes.prepare_object(r.model, r.diameter).qs.points)
        F = 2.0 * np.outer(V[:, 2], V[:, 2]) - np.eye(3)
        return (p - c) @ F.T + c
    return Transformed(OracleProposer(gt, 0.0), turn)


def test_refine_with_turns_recovers_a_turned_pose(setup):
    """refine=R: the best hypotheses and their 180-degree turns are refined on the dense cloud and chosen again
    by depth; from hypotheses that are all turned the wrong way, only that recovers the pose."""
    data, run = setup
    ds, gt, req = _largest_request(data)
    base = PoseEstimator(run, paper(steps=1))
    kw = dict(steps=1, hypotheses=2, select="depth")
    (plain,) = PoseEstimator(run, paper(**kw), proposer=_turned(gt, base)).estimate([req])
    (noflip,) = PoseEstimator(run, paper(refine=2, flips=False, **kw), proposer=_turned(gt, base)).estimate([req])
    est = PoseEstimator(run, paper(refine=2, **kw), proposer=_turned(gt, base))
    (e,) = est.estimate([req])
    assert _mssd_over_diameter(ds, gt, req, plain) > 0.2  # the turned pose is really wrong
    assert _mssd_over_diameter(ds, gt, req, noflip) > 0.2  # dense ICP alone does not turn it back
    assert e.ok and _mssd_over_diameter(ds, gt, req, e) < 0.05
    assert 0.0 <= e.check <= 1.0 and e.score == pytest.approx(e.check)  # the score is the depth check
    assert e.times["verify"] > 0 and e.T_mm.shape == plain.T_mm.shape
    fit = PoseEstimator(run, paper(steps=1)).estimate([req])[0]
    assert 0.0 <= fit.check <= 1.0 and fit.score == pytest.approx(fit.check)  # whatever the selection
    with pytest.raises(FloseInputError, match="refine"):
        paper(refine=-1)


def test_refine_exit_skips_the_other_hypotheses_only_when_the_best_scores_enough(setup, monkeypatch):
    """refine_exit: with the oracle flow the best hypothesis, refined with its turns, scores a high depth check, so
    the others are not refined (4 ICPs instead of 8) and the pose is right; a threshold no pose reaches refines
    all of them in two rounds and keeps exactly the pose of the one-round refinement."""
    data, run = setup
    ds, gt, req = _largest_request(data)
    calls: list[int] = []
    orig = selection.icp_batch
    monkeypatch.setattr(selection, "icp_batch", lambda jobs, params: calls.append(len(jobs)) or orig(jobs, params))
    kw = dict(steps=1, hypotheses=2, select="depth", refine=2, refine_merge=None)
    (full,) = oracle(run, gt, **kw).estimate([req])
    assert calls == [8]
    calls.clear()
    (quick,) = oracle(run, gt, refine_exit=0.5, **kw).estimate([req])
    assert calls == [4] and quick.check >= 0.5 and _mssd_over_diameter(ds, gt, req, quick) < 0.05
    calls.clear()
    (late,) = oracle(run, gt, refine_exit=1.5, **kw).estimate([req])
    assert calls == [4, 4] and np.array_equal(late.R, full.R) and np.array_equal(late.t, full.t)


def test_turned_poses_keep_the_centre_and_turn_by_180_degrees():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(2000, 3)) * [30.0, 10.0, 3.0] + [5.0, -2.0, 1.0]
    c, V = principal_axes(P)
    assert np.allclose(c, P.mean(0)) and np.allclose(np.abs(V[:, 2]), [1, 0, 0], atol=0.02)  # longest axis last
    R, t = random_rotation(rng), np.array([10.0, 20.0, 500.0])
    for R1, t1 in turned_poses(R, t, c, V):
        assert np.allclose(R1 @ c + t1, R @ c + t)  # the model centre stays where it was
        assert rotation_angle_deg(R, R1) == pytest.approx(180.0, abs=1e-4)
        assert np.linalg.det(R1) == pytest.approx(1.0)
    R2s = [turned_poses(R1, t1, c, V)[k] for k, (R1, t1) in enumerate(turned_poses(R, t, c, V))]
    for R2, t2 in R2s:  # turning twice about the same axis is the identity
        assert np.allclose(R2, R) and np.allclose(t2, t)


def test_depth_plus_appearance_selection(setup, tmp_path):
    """select='depth+appearance': the pose is still right with the oracle flow, its appearance agreement is
    reported next to the depth check (the score stays the depth check); a checkpoint without appearance features
    is refused in one line."""
    data, run = setup
    ds, gt, req = _largest_request(data)
    est = oracle(run, gt, 0.0, steps=1, hypotheses=2, select="depth+appearance", refine=1)
    (e,) = est.estimate([req])
    assert e.ok and _mssd_over_diameter(ds, gt, req, e) < 0.05
    assert -1.0 <= e.appearance <= 1.0 and e.appearance > 0.5  # features agree under the right pose
    assert e.score == pytest.approx(e.check) and e.to_json()["appearance_check"] == pytest.approx(e.appearance)
    assert not np.isfinite(oracle(run, gt, steps=1, select="depth").estimate([req])[0].appearance)
    noapp = tmp_path / "noapp"
    shutil.copytree(run, noapp)
    cfg = json.loads((noapp / "config.json").read_text())
    (noapp / "config.json").write_text(json.dumps({**cfg, "use_appearance": False}))
    with pytest.raises(FloseInputError, match="appearance"):
        PoseEstimator(noapp, paper(select="depth+appearance"))
