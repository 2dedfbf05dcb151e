"""Typed boundary objects between stages. Units and frames follow :mod:`flose.conventions`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Camera:
    """Pinhole camera of one image.

    K: (3, 3) float64 intrinsics, pixels; integer pixel coordinates are pixel centres.
    width, height: image size in pixels.
    depth_scale: multiply a depth PNG value by this to get millimetres (BOP ``depth_scale``).
    """

    K: np.ndarray
    width: int
    height: int
    depth_scale: float = 1.0

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


@dataclass(frozen=True)
class Symmetries:
    """BOP symmetry annotation of an object (``models_info.json``).

    discrete: (D, 4, 4) float64 transforms in the model frame, translation in mm (identity not included).
    continuous: list of ``(axis (3,), offset (3,) mm)`` rotation symmetries.
    """

    discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    continuous: tuple = ()

    @property
    def is_symmetric(self) -> bool:
        return len(self.discrete) > 0 or len(self.continuous) > 0


@dataclass(frozen=True)
class ModelInfo:
    """Entry of ``models_info.json``: diameter (mm, max pairwise vertex distance), bbox, symmetries."""

    obj_id: int
    diameter: float
    min_xyz: np.ndarray  # (3,) mm
    size_xyz: np.ndarray  # (3,) mm
    symmetries: Symmetries = field(default_factory=Symmetries)


@dataclass
class ObjectModel:
    """A triangle mesh in the model frame, millimetres.

    vertices: (V, 3) float64 mm.  faces: (F, 3) int64 vertex indices.
    vertex_normals: (V, 3) float64 unit vectors or None.
    vertex_colors: (V, 3) uint8 RGB or None.
    uv: (V, 2) float64 texture coordinates in [0, 1] (v up, as in PLY/OBJ) or None.
    texture: (Ht, Wt, 3) uint8 RGB texture image or None.
    """

    obj_id: int
    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    path: str | None = None


@dataclass(frozen=True)
class GTInstance:
    """One ground-truth object instance in an image.

    R: (3, 3) float64, t: (3,) float64 mm (model -> camera).  gt_id: index in ``scene_gt.json``.
    visib_fract: fraction of the silhouette that is visible (BOP 2019 rule), or None if unknown.
    bbox_obj, bbox_visib: ``[x, y, w, h]`` px (BOP ``calc_2d_bbox``: w = x_max - x_min), or None.
    """

    obj_id: int
    gt_id: int
    R: np.ndarray
    t: np.ndarray
    visib_fract: float | None = None
    px_count_visib: int | None = None
    bbox_obj: tuple | None = None
    bbox_visib: tuple | None = None


@dataclass(frozen=True)
class Estimate:
    """One pose estimate (one row of a BOP results CSV).

    R: (3, 3) float64, t: (3,) float64 mm (model -> camera).  score: higher is more confident.
    time: seconds spent on the whole image (BOP: the same value for every estimate of one image), -1 if unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    time: float = -1.0


@dataclass(frozen=True)
class Target:
    """One entry of ``test_targets_bop19.json``: evaluate ``inst_count`` instances of ``obj_id``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass
class Frame:
    """One RGB-D image of a BOP scene with its annotations.

    rgb: (H, W, 3) uint8 or None.  depth: (H, W) float32 mm (0 = missing) or None.
    gts: ground-truth instances (empty at pure inference time).
    masks, masks_visib: dict gt_id -> (H, W) bool, loaded on demand (may be empty).
    """

    scene_id: int
    im_id: int
    camera: Camera
    rgb: np.ndarray | None = None
    depth: np.ndarray | None = None
    gts: list[GTInstance] = field(default_factory=list)
    masks: dict[int, np.ndarray] = field(default_factory=dict)
    masks_visib: dict[int, np.ndarray] = field(default_factory=dict)
