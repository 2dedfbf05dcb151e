"""A checkpoint's appearance backend can be pointed elsewhere (same backend, weights in another place); another
backend is refused in one line, at predict time and at export."""

import json

import pytest

from flose.checkpoint import export_checkpoint, same_backend
from flose.errors import FloseInputError
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator


def test_same_backend_keeps_the_backend_and_refuses_another():
    assert same_backend("dinov2:/their/dir", "dinov2:/my/dir,input_size=448", "x") == "dinov2:/my/dir,input_size=448"
    with pytest.raises(FloseInputError, match="another backend"):
        same_backend("dinov2:/their/dir", "xfeat", "config.json")


def test_predict_and_export_take_a_new_location(tiny_run, tmp_path):
    _, run = tiny_run
    trained = json.loads((run / "config.json").read_text())["appearance"]
    est = PoseEstimator(run, InferenceConfig.preset("paper", steps=1), appearance=trained + ",batch_size=4")
    assert est.backend is not None
    with pytest.raises(FloseInputError, match="another backend"):
        PoseEstimator(run, InferenceConfig.preset("paper", steps=1), appearance="xfeat")
    export_checkpoint(run, tmp_path / "ck", appearance=trained)
    assert json.loads((tmp_path / "ck" / "config.json").read_text())["appearance"] == trained
    with pytest.raises(FloseInputError, match="another backend"):
        export_checkpoint(run, tmp_path / "ck2", appearance="xfeat")
