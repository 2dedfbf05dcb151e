"""The training tests' shared dataset: one scene of three 320 x 240 train_pbr images (read only)."""

import pytest

from flose.synth import SynthConfig, generate_dataset


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "synth"
    generate_dataset(root, scenes=1, images_per_scene=3, seed=5, splits=("train_pbr",),
                     config=SynthConfig(width=320, height=240), progress=False)
    return root
