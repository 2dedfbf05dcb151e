"""SIGKILL in the middle of `flose synth`, `flose predict`, `flose train` and one rank of a torchrun `train`, then the
same command again: the result equals an uninterrupted run's (no half-written file survives, nothing is lost or done twice with other settings)."""

import csv
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

FLOSE = [sys.executable, "-m", "flose.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _kill_when(cmd: list, ready, timeout: float = 240.0) -> None:
    """Start ``cmd``, SIGKILL it as soon as ``ready()`` is true; fail if it finishes first."""
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    try:
        while not ready():
            if proc.poll() is not None:
                pytest.fail(f"{cmd[:4]} finished before it could be interrupted (make the job longer)")
            if time.time() - t0 > timeout:
                pytest.fail(f"{cmd[:4]} never reached the point to interrupt")
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


SYNTH = ["synth", "--scenes", "3", "--images-per-scene", "2", "--seed", "5", "--splits", "test",
         "--width", "160", "--height", "120", "-q"]


@pytest.mark.slow
def test_synth_killed_then_resumed_equals_an_uninterrupted_run(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"
    subprocess.run(FLOSE + ["-q"] + SYNTH[:-1] + ["--out", str(full)], env=ENV, check=True)
    _kill_when(FLOSE + ["-q"] + SYNTH[:-1] + ["--out", str(part)],
               lambda: (part / "test" / "000000" / "scene_gt_info.json").is_file())
    assert not (part / "test" / "000002" / "scene_gt_info.json").is_file()  # really interrupted
    r = subprocess.run(FLOSE + ["-q"] + SYNTH[:-1] + ["--out", str(part)], env=ENV, capture_output=True, text=True)
    assert r.returncode == 2 and "--resume" in r.stderr  # a plain rerun does not mix old and new scenes
    subprocess.run(FLOSE + ["-q"] + SYNTH[:-1] + ["--out", str(part), "--resume"], env=ENV, check=True)
    a, b = _files(full), _files(part)
    a.pop("synth_config.json"), b.pop("synth_config.json")  # holds nothing run-specific, but compared below
    assert a == b
    r = subprocess.run(FLOSE + ["-q", "synth", "--scenes", "4", "--images-per-scene", "2", "--seed", "5", "--splits", "test",
                                "--width", "160", "--height", "120", "--out", str(part), "--resume"],
                       env=ENV, capture_output=True, text=True)
    assert r.returncode == 2 and "other settings" in r.stderr and "Traceback" not in r.stderr


def _rows(p: Path) -> list:
    return [row[:6] for row in list(csv.reader(open(p)))[1:]]  # every column but the time


@pytest.mark.slow
def test_predict_killed_then_resumed_equals_an_uninterrupted_run(tmp_path):
    data = tmp_path / "data"
    subprocess.run(FLOSE + ["-q", "synth", "--scenes", "1", "--images-per-scene", "4", "--seed", "1000", "--splits", "test",
                            "--width", "320", "--height", "240", "--out", str(data)], env=ENV, check=True)
    args = ["-q", "predict", "--dataset", str(data), "--preset", "paper", "--steps", "1", "--threads", "1"]
    subprocess.run(FLOSE + args + ["--out", str(tmp_path / "full.csv")], env=ENV, check=False)
    out = tmp_path / "part.csv"
    journal = tmp_path / "part.csv.partial.jsonl"
    _kill_when(FLOSE + args + ["--out", str(out)],
               lambda: journal.is_file() and len(journal.read_text().splitlines()) >= 2)
    assert not out.exists() and journal.is_file()
    r = subprocess.run(FLOSE + args + ["--out", str(out)], env=ENV, capture_output=True, text=True)
    assert r.returncode in (0, 5), r.stderr
    assert _rows(out) == _rows(tmp_path / "full.csv") and len(_rows(out)) > 0
    assert not journal.exists()


_TRAIN = """
import sys
from dataclasses import replace
from flose.config import FloseConfig
from flose.training import train
cfg = FloseConfig.preset_config("tiny")
cfg = replace(cfg, train=replace(cfg.train, steps_encoder=int(sys.argv[3]), steps_flow=2, checkpoint_minutes=0.0002))
train(cfg, sys.argv[1], "train_pbr", sys.argv[2], progress=False, resume=len(sys.argv) > 4)
"""


@pytest.mark.slow
def test_train_killed_then_resumed_equals_an_uninterrupted_run(tmp_path):
    """SIGKILL while `train` writes a checkpoint every few steps; `--resume` gives the weights of an uninterrupted
    run, bit for bit (the state file carries its own step, so weights and step count always belong together)."""
    from safetensors.torch import load_file

    data = tmp_path / "data"
    subprocess.run(FLOSE + ["-q", "synth", "--scenes", "1", "--images-per-scene", "3", "--seed", "3", "--splits", "train_pbr",
                            "--width", "160", "--height", "120", "--out", str(data)], env=ENV, check=True)
    steps = "150"
    full, part = tmp_path / "full", tmp_path / "part"
    subprocess.run([sys.executable, "-c", _TRAIN, str(data), str(full), steps], env=ENV, check=True)

    def mid_phase():
        p = part / "train_state" / "encoder.json"
        try:
            return p.is_file() and 20 <= __import__("json").loads(p.read_text())["step"]
        except ValueError:
            return False

    _kill_when([sys.executable, "-c", _TRAIN, str(data), str(part), steps], mid_phase)
    assert not (part / "encoder.safetensors").is_file()  # killed mid-phase
    subprocess.run([sys.executable, "-c", _TRAIN, str(data), str(part), steps, "resume"], env=ENV, check=True)
    for name in ("encoder.safetensors", "flow.safetensors"):
        a, b = load_file(str(full / name)), load_file(str(part / name))
        assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a), name


_TRAIN_DDP = """
import os, sys
from dataclasses import replace
import torch
from flose.config import FloseConfig
from flose.training import train
torch.set_num_threads(1)
cfg = FloseConfig.preset_config("tiny")
cfg = replace(cfg, train=replace(cfg.train, steps_encoder=int(sys.argv[3]), steps_flow=2, checkpoint_minutes=0.0002,
                                 batch_size=4, micro_batch=2))
open(os.path.join(sys.argv[2] + ".pids", os.environ["RANK"]), "w").write(str(os.getpid()))
train(cfg, sys.argv[1], "train_pbr", sys.argv[2], progress=False, device="cpu", resume=len(sys.argv) > 4)
"""


@pytest.mark.slow
def test_ddp_train_with_one_rank_killed_resumes_to_the_uninterrupted_weights(tmp_path):
    """torchrun, 2 gloo processes: SIGKILL rank 1 mid-phase; torchrun stops the group; the same torchrun command
    with resume gives the weights of an uninterrupted 2-process run (checkpoints are rank 0's, written atomically,
    and carry their own step)."""
    from safetensors.torch import load_file

    data = tmp_path / "data"
    subprocess.run(FLOSE + ["-q", "synth", "--scenes", "1", "--images-per-scene", "3", "--seed", "3", "--splits", "train_pbr",
                            "--width", "160", "--height", "120", "--out", str(data)], env=ENV, check=True)
    script = tmp_path / "train_ddp.py"
    script.write_text(_TRAIN_DDP)
    run = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--max-restarts", "0",
           "--master-port", str(_free_port()), str(script), str(data)]
    steps = "80"
    full, part = tmp_path / "full", tmp_path / "part"
    for d in (full, part):
        Path(str(d) + ".pids").mkdir()
    subprocess.run(run + [str(full), steps], env=ENV, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    proc = subprocess.Popen(run + [str(part), steps], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    state, pid1 = part / "train_state" / "encoder.json", Path(str(part) + ".pids") / "1"
    t0 = time.time()
    try:
        while True:
            try:
                if state.is_file() and __import__("json").loads(state.read_text())["step"] >= 20 and pid1.is_file():
                    break
            except ValueError:
                pass
            if proc.poll() is not None:
                pytest.fail("the 2-process run finished before rank 1 could be killed (make it longer)")
            if time.time() - t0 > 240:
                pytest.fail("the 2-process run never reached step 20")
            time.sleep(0.05)
        os.kill(int(pid1.read_text()), signal.SIGKILL)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode != 0  # torchrun reports the lost rank and stops the other one
    assert not (part / "encoder.safetensors").is_file()  # killed mid-phase
    subprocess.run(run + [str(part), steps, "resume"], env=ENV, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    for name in ("encoder.safetensors", "flow.safetensors"):
        a, b = load_file(str(full / name)), load_file(str(part / name))
        assert a.keys() == b.keys()
        worst = max(float((a[k] - b[k]).abs().max()) for k in a)
        assert worst == 0.0, (name, worst)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
