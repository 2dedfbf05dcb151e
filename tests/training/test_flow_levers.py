"""The flow-phase levers of TrainConfig: the law of the training times (``time_dist``) and the rotation curriculum
(``rot_curriculum``); old config.json files without them still load."""

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

import flose.training.data as td
from flose.checkpoint import PHASES
from flose.config import FloseConfig
from flose.flow.cfm import sample_time
from flose.training import TrainData

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "src" / "flose" / "assets" / "default_model"


@pytest.fixture(scope="module")
def prepared(data, tmp_path_factory):
    return TrainData(FloseConfig.preset_config("tiny"), data, "train_pbr", tmp_path_factory.mktemp("levers"),
                     progress=False)


def _with(prepared, **train_kw):
    """The same prepared data (shards, index, query sets) under other training settings; its first two instances
    also stand for the validation pool (three images have no held-out one)."""
    d = copy.copy(prepared)
    d.cfg = replace(prepared.cfg, train=replace(prepared.cfg.train, **train_kw))
    d.val_idx = prepared.train_idx[:2]
    return d


def _draws(kind: str, n: int = 4000) -> np.ndarray:
    return np.array([td.flow_time(np.random.default_rng([7, i]), kind) for i in range(n)])


def test_u_shaped_draws_are_the_old_ones():
    """The default law gives the draws the trainer made before time_dist existed (old runs reproduce)."""
    for i in range(50):
        rng, ref = np.random.default_rng([3, i]), np.random.default_rng([3, i])
        g = torch.Generator().manual_seed(int(ref.integers(2**62)))
        assert td.flow_time(rng) == float(sample_time(1, g, kind="u_shaped", clamp=(0.01, 1.0), a=4.0)[0])
        assert rng.integers(1 << 30) == ref.integers(1 << 30)  # one draw of rng, whatever the law


def test_time_laws_have_their_distributions():
    uni, logit, u = _draws("uniform"), _draws("logit_normal"), _draws("u_shaped")
    assert stats.kstest(uni, "uniform", args=(0.01, 0.99)).pvalue > 1e-3
    inner = logit[(logit > 0.01) & (logit < 1.0)]
    assert abs(np.mean(np.log(inner / (1 - inner)))) < 0.1 and abs(np.std(np.log(inner / (1 - inner))) - 1) < 0.1
    # u-shaped: the ends much more likely than the middle; logit-normal: the opposite
    mid = lambda x: np.mean((x > 0.4) & (x < 0.6))  # noqa: E731
    assert mid(u) < 0.06 and mid(logit) > 0.25 and 0.15 < mid(uni) < 0.25
    lo = np.float32(0.01)  # the clamp, in float32
    assert uni.min() >= lo and u.min() >= lo and logit.min() >= lo and logit.max() <= 1.0


def test_training_samples_use_the_configured_law_and_validation_keeps_u_shaped(prepared, monkeypatch):
    kinds = []
    real = td.flow_time
    monkeypatch.setattr(td, "flow_time", lambda rng, kind="u_shaped": kinds.append(kind) or real(rng, kind))
    d = _with(prepared, time_dist="logit_normal")
    d.sample("flow", 0, 0)
    d.sample("flow", 0, 0, val=True)
    assert kinds == ["logit_normal", "u_shaped"]


def test_curriculum_weight_is_a_ramp_of_the_step():
    w = [td.curriculum_weight("flow", s, 1000, 0.5) for s in (0, 250, 500, 501, 999)]
    assert w == [1.0, 0.5, 0.0, 0.0, 0.0]
    assert td.curriculum_weight("encoder", 0, 1000, 0.5) == 0.0 and td.curriculum_weight("flow", 0, 1000, 0.0) == 0.0


def test_rotation_curriculum_turns_t_into_the_model_frame_at_step_0_and_not_at_the_ramp_end(prepared):
    off, on = _with(prepared, steps_flow=100), _with(prepared, steps_flow=100, rot_curriculum=0.5)
    for i in range(4):
        s0, ref = on.sample("flow", 0, i), off.sample("flow", 0, i)
        # step 0: T' is T^r about its centroid (R_gt^T T, up to the centroid shift), normals turned alike
        np.testing.assert_allclose(s0.t, s0.t_r - s0.t_r.mean(0), atol=2e-5)
        np.testing.assert_allclose(s0.t_nrm, _turned(ref, on, i), atol=2e-5)
        np.testing.assert_array_equal(s0.t_r, ref.t_r)
        np.testing.assert_array_equal(s0.meta["noise"], ref.meta["noise"])
        assert s0.meta["flow_t"] == ref.meta["flow_t"]
        for step in (50, 70):  # at and after the ramp end: T unchanged
            a, b = on.sample("flow", step, i), off.sample("flow", step, i)
            np.testing.assert_array_equal(a.t, b.t)
            np.testing.assert_array_equal(a.t_nrm, b.t_nrm)
        # half-way (step 25, w = 0.5): T turned by half the angle of R_gt^T
        a, b = on.sample("flow", 25, i), off.sample("flow", 25, i)
        full = Rotation.from_matrix(_gt_R(on, "flow", 25, i).T).magnitude()
        turned = Rotation.align_vectors(a.t - a.t.mean(0), b.t - b.t.mean(0))[0].magnitude()
        assert turned == pytest.approx(full / 2, abs=1e-3)
    v_on, v_off = on.sample("flow", 0, 0, val=True), off.sample("flow", 0, 0, val=True)
    np.testing.assert_array_equal(v_on.t, v_off.t)  # validation never turned
    np.testing.assert_array_equal(on.sample("encoder", 0, 0).t, off.sample("encoder", 0, 0).t)


def _gt_R(d: TrainData, phase: str, step: int, i: int) -> np.ndarray:
    """The GT rotation of the instance that sample ``i`` of ``step`` draws (its first rng draw picks it)."""
    rng = np.random.default_rng([d.cfg.train.seed, PHASES.index(phase), step, i])
    return d.R[int(d.train_idx[int(rng.integers(len(d.train_idx)))])]


def _turned(ref, d: TrainData, i: int) -> np.ndarray:
    """The untouched sample's normals turned by R_gt^T (rows)."""
    return ref.t_nrm.astype(np.float64) @ _gt_R(d, "flow", 0, i)


def test_old_configs_without_the_lever_fields_load():
    d = FloseConfig().to_dict()
    for k in ("time_dist", "rot_curriculum"):
        del d["train"][k]
    cfg = FloseConfig.from_dict(json.loads(json.dumps(d)))
    assert cfg.train.time_dist == "u_shaped" and cfg.train.rot_curriculum == 0.0
    packaged = json.loads((DEFAULT_MODEL / "config.json").read_text())  # trained with the logit-normal law
    assert FloseConfig.from_dict(packaged).train.time_dist == packaged["train"]["time_dist"] == "logit_normal"
