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

__version__ = "0.1.0"

# The public names, loaded on first use (PEP 562; their types for checkers and IDEs: __init__.pyi), so that
# `import flose.eval.evaluate` does not import torch and the networks through the inference API (an evaluation
# worker starts in a fraction of the time).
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

__all__ = ["BopDataset", "Camera", "DEFAULT_CHECKPOINT", "FloseInputError", "InferenceConfig", "ObjectModel", "PRESETS",
           "PoseEstimate", "PoseEstimator", "PoseRequest", "load_example", "load_mesh", "parse_camera", "read_camera",
           "__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'flose' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
