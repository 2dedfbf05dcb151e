# Types of flose's lazily loaded public names (flose/__init__.py loads them on first use).
from flose.errors import FloseInputError as FloseInputError
from flose.inference.config import PRESETS as PRESETS
from flose.inference.config import InferenceConfig as InferenceConfig
from flose.inference.estimator import DEFAULT_CHECKPOINT as DEFAULT_CHECKPOINT
from flose.inference.estimator import PoseEstimator as PoseEstimator
from flose.inference.example import load_example as load_example
from flose.inference.types import PoseEstimate as PoseEstimate
from flose.inference.types import PoseRequest as PoseRequest
from flose.io.bop import BopDataset as BopDataset
from flose.io.bop import parse_camera as parse_camera
from flose.io.bop import read_camera as read_camera
from flose.io.mesh import load_mesh as load_mesh
from flose.types import Camera as Camera
from flose.types import ObjectModel as ObjectModel

__version__: str
__all__ = ["BopDataset", "Camera", "DEFAULT_CHECKPOINT", "FloseInputError", "InferenceConfig", "ObjectModel", "PRESETS",
           "PoseEstimate", "PoseEstimator", "PoseRequest", "load_example", "load_mesh", "parse_camera", "read_camera",
           "__version__"]
