"""Flose: 6D object pose estimation from RGB-D images by conditional flow matching, with BOP tools.

The public API:

>>> from flose import InferenceConfig, PoseEstimator, load_example
>>> est = PoseEstimator(config=InferenceConfig.preset("accurate"))   # the packaged model
>>> [pose] = est.estimate([load_example("lmo_can")])                 # a real LM-O image that ships with flose
>>> print(pose.status, pose.R, pose.t)                               # model -> camera, t in mm

See README.md for the command line and docs/ for the method, results and layout.
"""

from flose.errors import FloseInputError
from flose.inference.config import PRESETS, InferenceConfig
from flose.inference.estimator import DEFAULT_CHECKPOINT, PoseEstimator
from flose.inference.example import load_example
from flose.inference.types import PoseEstimate, PoseRequest
from flose.io.bop import BopDataset, parse_camera, read_camera
from flose.io.mesh import load_mesh
from flose.types import Camera, ObjectModel

__version__ = "0.1.0"

__all__ = ["BopDataset", "Camera", "DEFAULT_CHECKPOINT", "FloseInputError", "InferenceConfig", "ObjectModel", "PRESETS",
           "PoseEstimate", "PoseEstimator", "PoseRequest", "load_example", "load_mesh", "parse_camera", "read_camera",
           "__version__"]
