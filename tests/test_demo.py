"""`flose demo` end to end on the packaged checkpoint: a tiny synthetic split and the bundled real LM-O image."""

import json

import pytest

from flose.cli import main
from flose.inference.estimator import DEFAULT_CHECKPOINT
from flose.inference.example import EXAMPLES_DIR


def test_packaged_checkpoint_and_real_example_are_installed():
    for f in ("config.json", "objects.json", "pca.safetensors", "encoder.safetensors", "flow.safetensors"):
        assert (DEFAULT_CHECKPOINT / f).is_file(), f
    for f in ("rgb.png", "depth.png", "camera.json", "mask.png", "model.ply", "object.json", "README.md"):
        assert (EXAMPLES_DIR / "lmo_can" / f).is_file(), f
    assert "CC BY-SA 4.0" in (EXAMPLES_DIR / "lmo_can" / "README.md").read_text()


@pytest.mark.slow
def test_demo_poses_the_real_can_with_the_default_preset(tmp_path):
    """The default (accurate) preset on the bundled real LM-O image: the pose is right at the BOP threshold
    (MSSD <= 0.1 diameter), with no ../shared folder needed."""
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--scenes", "1", "--images-per-scene", "1", "--threads", "1"]) == 0
    rep = json.loads((out / "demo_report.json").read_text())
    assert rep["settings"]["preset"] == "accurate"
    real = rep["real_example"]
    assert real["status"] == "ok" and real["mssd_over_diameter"] < 0.1, real
    assert real["rotation_error_deg"] < 10 and real["translation_error_mm"] < 20, real
    assert rep["synthetic"]["summary"]["estimates"] > 0
    assert set(rep["synthetic"]["summary"]["mean_seconds_per_object"]) >= {"flow", "solver", "verify", "total"}
    assert list((out / "overlays_synth").glob("*.png")) and (out / "lmo_can" / "overlay.png").is_file()


@pytest.mark.slow
def test_demo_paper_switch_runs_the_papers_inference(tmp_path):
    """`flose demo --paper`: K = 10, one flow sample, ICP fitness, no refinement, the checkpoint's N."""
    out = tmp_path / "demo"
    assert main(["demo", "--paper", "--out", str(out), "--scenes", "1", "--images-per-scene", "1", "--threads", "1"]) == 0
    rep = json.loads((out / "demo_report.json").read_text())
    cfg = rep["settings"]["inference_config"]
    assert (cfg["steps"], cfg["hypotheses"], cfg["select"], cfg["refine"], cfg["points"]) == (10, 1, "fitness", 0, None)
    assert rep["settings"]["preset"] == "paper"
    assert rep["settings"]["points"] == json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())["n_points"]
