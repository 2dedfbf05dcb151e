"""Flose: 6D object pose estimation from RGB-D images by conditional flow matching, with BOP tools.

The public API:

>>> from flose import InferenceConfig, PoseEstimator, load_example
>>> est = PoseEstimator(config=InferenceConfig.preset("accurate"))   # the packaged model
>>> [pose] = est.estimate([load_example("lmo_can")])                 # a real LM-O image that ships with flose
>>> print(pose.status, pose.R, pose.t)                               # model -> camera, t in mm

See README.md for the command line and docs/ for the method, results and layout.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

# The public names, loaded on first use (PEP 562): `import flose.eval.evaluate` or `flose --help` then does not
# import torch and the networks through the inference API (an evaluation worker starts in a fraction of the time).
_EXPORTS = {
    "FloseInputError": "flose.errors",
    "PRESETS": "flose.inference.config", "InferenceConfig": "flose.inference.config",
    "DEFAULT_CHECKPOINT": "flose.inference.estimator", "PoseEstimator": "flose.inference.estimator",
    "load_example": "flose.inference.example",
    "PoseEstimate": "flose.inference.types", "PoseRequest": "flose.inference.types",
    "BopDataset": "flose.io.bop", "parse_camera": "flose.io.bop", "read_camera": "flose.io.bop",
    "load_mesh": "flose.io.mesh",
    "Camera": "flose.types", "ObjectModel": "flose.types",
}

__all__ = [*sorted(_EXPORTS), "__version__"]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the names come from __getattr__
    from flose.errors import FloseInputError
    from flose.inference.config import PRESETS, InferenceConfig
    from flose.inference.estimator import DEFAULT_CHECKPOINT, PoseEstimator
    from flose.inference.example import load_example
    from flose.inference.types import PoseEstimate, PoseRequest
    from flose.io.bop import BopDataset, parse_camera, read_camera
    from flose.io.mesh import load_mesh
    from flose.types import Camera, ObjectModel


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'flose' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
