"""Synthetic BOP datasets (``flose synth``): built-in procedural objects or your own meshes, rendered into
train_pbr-like and test splits with ground truth, masks and a depth-sensor model."""

from flose.synth.config import SynthConfig
from flose.synth.generate import generate_dataset
from flose.synth.objects import BUILTIN_NAMES, builtin_objects

__all__ = ["BUILTIN_NAMES", "SynthConfig", "builtin_objects", "generate_dataset"]
