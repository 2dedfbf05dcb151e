"""Test-suite root: ``tests.helpers`` holds the shared helpers (paths, oracles, toy data)."""

import pytest


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A 2-image synthetic dataset (train_pbr + test, 160 x 120) and a ``tiny``-preset run trained on it:
    the smallest whole inference path (device, precision and sharding tests)."""
    from flose.config import FloseConfig
    from flose.synth import SynthConfig, generate_dataset
    from flose.training import train

    root = tmp_path_factory.mktemp("tiny_run")
    data = root / "synth"
    generate_dataset(data, scenes=1, images_per_scene=2, seed=0, splits=("train_pbr", "test"),
                     config=SynthConfig(width=160, height=120), progress=False)
    run = root / "run"
    train(FloseConfig.preset_config("tiny"), data, "train_pbr", run, progress=False)
    return data, run
