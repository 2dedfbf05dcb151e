"""Inference: RGB-D observations of known objects -> 6D poses (:class:`PoseEstimator`), and the runners that
drive it over a BOP split or a user's example folder."""

from flose.inference.estimator import DEFAULT_CHECKPOINT, PoseEstimate, PoseEstimator, PoseRequest
from flose.inference.dataset import predict_dataset
from flose.inference.example import load_example, predict_example

__all__ = ["DEFAULT_CHECKPOINT", "PoseEstimate", "PoseEstimator", "PoseRequest", "load_example", "predict_dataset",
           "predict_example"]
