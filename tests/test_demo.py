"""`flose demo` end to end on the packaged checkpoint (a tiny synthetic split + the real sets when present)."""

import json

from flose.cli import main
from flose.inference.estimator import DEFAULT_CHECKPOINT

from conftest import SHARED


def test_packaged_checkpoint_is_complete():
    for f in ("config.json", "objects.json", "pca.safetensors", "encoder.safetensors", "flow.safetensors"):
        assert (DEFAULT_CHECKPOINT / f).is_file(), f
    objs = json.loads((DEFAULT_CHECKPOINT / "objects.json").read_text())
    assert len(objs["fingerprints"]) == 9  # 7 built-in objects + LM-O obj 5 + the TYO-L basket


def test_demo_runs_end_to_end(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--scenes", "1", "--images-per-scene", "1", "--real", str(SHARED / "data" / "real"),
                 "--threads", "1", "--steps", "2", "--hypotheses", "2", "--refine", "1"]) == 0
    rep = json.loads((out / "demo_report.json").read_text())
    st = rep["settings"]
    assert (st["hypotheses"], st["select"], st["steps"], st["refine"]) == (2, "depth+appearance", 2, 1)  # the default select
    s = rep["synthetic"]["scores"]
    assert 0.0 <= s["bop19_average_recall"] <= 1.0
    assert rep["synthetic"]["summary"]["estimates"] + rep["synthetic"]["summary"]["failed"] > 0
    assert set(rep["synthetic"]["summary"]["mean_seconds_per_object"]) >= {"flow", "solver", "total"}
    assert list((out / "overlays_synth").glob("*.png"))
    if (SHARED / "data" / "real" / "lmo" / "test").is_dir():
        assert "lmo" in rep and "tyol" in rep
        assert (out / "flose_lmo-test.csv").is_file()


def test_demo_paper_switch_runs_the_papers_inference(tmp_path):
    """`flose demo --paper`: K = 10, one flow sample, ICP fitness, no refinement, the checkpoint's N (the default is
    the accurate multi-hypothesis setting)."""
    out = tmp_path / "demo"
    assert main(["demo", "--paper", "--out", str(out), "--scenes", "1", "--images-per-scene", "1",
                 "--real", str(tmp_path / "no_real"), "--threads", "1"]) == 0
    st = json.loads((out / "demo_report.json").read_text())["settings"]
    assert (st["steps"], st["hypotheses"], st["select"], st["refine"]) == (10, 1, "fitness", 0)
    assert st["points"] == json.loads((DEFAULT_CHECKPOINT / "config.json").read_text())["n_points"]
