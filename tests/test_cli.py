"""End-to-end CLI: synth -> check -> perturbed results -> evaluate -> show; user errors are one line, exit 2."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from flose.cli import main


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "synth"
    rc = main(["synth", "--out", str(out), "--scenes", "1", "--images-per-scene", "2", "--seed", "3",
               "--width", "320", "--height", "240", "--splits", "test"])
    assert rc == 0
    return out


def test_synth_output_passes_check(tiny, capsys):
    assert main(["check", str(tiny)]) == 0
    assert "OK" in capsys.readouterr().out


def test_check_finds_unit_and_camera_problems(tiny, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny, bad)
    cam_p = bad / "test" / "000000" / "scene_camera.json"
    cam = json.loads(cam_p.read_text())
    for k in cam:
        cam[k]["depth_scale"] = cam[k]["depth_scale"] / 1000.0  # depth now implausibly small (metres-like)
    cam_p.write_text(json.dumps(cam))
    assert main(["check", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "units disagree" in out and "depth_scale" in out
    del cam["0"]["depth_scale"]
    cam_p.write_text(json.dumps(cam))
    root_cam = json.loads((bad / "camera.json").read_text())
    root_cam.pop("depth_scale")  # the dataset-wide camera.json would otherwise supply it
    (bad / "camera.json").write_text(json.dumps(root_cam))
    assert main(["check", str(bad)]) == 1
    assert "depth_scale missing" in capsys.readouterr().out


def test_evaluate_perfect_results_scores_one(tiny, tmp_path, capsys):
    from flose.io.bop import BopDataset
    from flose.io.results import write_results_csv
    from flose.types import Estimate

    ds = BopDataset(tiny)
    ests = [Estimate(t.scene_id, t.im_id, t.obj_id, 1.0, g.R, g.t, 0.5)
            for t in ds.targets("test") for g in ds.scene_gt("test", t.scene_id)[t.im_id] if g.obj_id == t.obj_id]
    csv = tmp_path / "gt_synth-test.csv"
    write_results_csv(csv, ests)
    scores = tmp_path / "scores.json"
    assert main(["evaluate", "--dataset", str(tiny), "--results", str(csv), "--out", str(scores)]) == 0
    s = json.loads(scores.read_text())
    assert s["bop19_average_recall"] == 1.0 and s["bop19_average_time_per_image"] == 0.5
    png = tmp_path / "show.png"
    assert main(["show", "--dataset", str(tiny), "--scene", "0", "--image", "0", "--out", str(png),
                 "--results", str(csv), "--both"]) == 0
    img = np.array(Image.open(png))
    assert img.shape == (240 + 16, 640, 3) and img.std() > 10  # two labelled panels under a caption bar


def test_user_errors_are_one_line_without_traceback(tmp_path):
    bad = tmp_path / "r.csv"
    bad.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,1,1,0.5,1 0 0,0 0 1,1\n")
    p = subprocess.run([sys.executable, "-m", "flose.cli", "evaluate", "--dataset", str(tmp_path), "--results", str(bad)],
                       capture_output=True, text=True)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    lines = [l for l in p.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ")
    p = subprocess.run([sys.executable, "-m", "flose.cli", "check", str(tmp_path / "nope")], capture_output=True, text=True)
    assert p.returncode == 1 and "dataset folder not found" in p.stdout and "Traceback" not in p.stderr + p.stdout


@pytest.mark.parametrize("flag,value", [("--points", "8"), ("--match-weight", "-1"), ("--workers", "-1")])
def test_train_refuses_bad_settings_in_one_line(tiny, tmp_path, flag, value):
    r = subprocess.run([sys.executable, "-m", "flose.cli", "train", "--dataset", str(tiny), "--split", "test",
                        "--out", str(tmp_path / "run"), "--preset", "tiny", flag, value],
                       capture_output=True, text=True)
    assert r.returncode == 2 and f"{flag} {value}" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "run").exists()


def test_usage_errors_are_one_message_not_a_traceback():
    r = subprocess.run([sys.executable, "-m", "flose.cli", "train"], capture_output=True, text=True)
    assert r.returncode == 2 and "Missing option '--dataset'" in r.stderr and "Traceback" not in r.stderr


def test_a_library_value_error_is_one_line_and_debug_shows_it(monkeypatch, tmp_path, capsys):
    """An OSError/ValueError no check caught ends as one line with exit 2; FLOSE_DEBUG=1 re-raises it."""
    import flose.cli.data as cli_data

    def boom(*a, **k):
        raise ValueError("cannot reshape array of size 7\ninto shape (3,3)")

    monkeypatch.setattr(cli_data, "check_dataset", boom)
    monkeypatch.delenv("FLOSE_DEBUG", raising=False)
    assert main(["check", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "cannot reshape array of size 7 into shape" in err
    monkeypatch.setenv("FLOSE_DEBUG", "1")
    with pytest.raises(ValueError):
        main(["check", str(tmp_path)])
