"""Training (``flose train``): data preparation, the loop, and the run entry point."""

from flose.training.data import TrainData
from flose.training.run import train
from flose.training.trainer import Trainer

__all__ = ["TrainData", "Trainer", "train"]
