"""Synthetic-scene parameters (:class:`SynthConfig`), validated before anything is written.

Lengths are in mm, angles in degrees, ranges ``(lo, hi)``. :meth:`SynthConfig.validate` raises
:class:`flose.errors.FloseInputError` (one line: the field, the problem, the fix) for impossible values, so a bad
configuration fails before any file is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flose.errors import FloseInputError

__all__ = ["LMO_K", "SynthConfig"]

#: Intrinsics of LM-O (BOP ``lmo/camera.json``), for a 640 x 480 image.
LMO_K = ((572.4114, 0.0, 325.2611), (0.0, 573.57043, 242.04899), (0.0, 0.0, 1.0))


@dataclass
class SynthConfig:
    """Parameters of the synthetic scenes. Lengths in mm, angles in degrees, ranges ``(lo, hi)``.

    The arrangement is fixed within a scene (one arrangement, many views), so
    ``objects_per_image`` and ``distractors_per_image`` are drawn once per scene.
    """

    width: int = 640
    height: int = 480
    #: 3x3 intrinsics (nested rows); None: LM-O's (:data:`LMO_K`) scaled to ``width x height``.
    K: tuple | None = None
    objects_per_image: tuple[int, int] = (3, 6)
    distractors_per_image: tuple[int, int] = (1, 3)
    #: Objects are packed around random points of a disc of half this diameter (they end up in
    #: a cluster about this wide), each at a random gap of 0..max_gap_mm from its neighbours.
    cluster_width_mm: float = 300.0
    max_gap_mm: float = 30.0
    #: Probability of a "stable" resting pose (a bounding-box face down, small tilt, random yaw);
    #: otherwise a uniformly random rotation. Either way the lowest vertex touches the table.
    stable_pose_prob: float = 0.7
    camera_distance_mm: tuple[float, float] = (450.0, 1100.0)
    elevation_deg: tuple[float, float] = (20.0, 75.0)
    #: Camera roll about its optical axis, uniform in +-roll_deg.
    roll_deg: float = 10.0
    #: Fraction of the annotated object centres that must project inside the image.
    min_centres_inside: float = 0.8
    lights_per_image: tuple[int, int] = (1, 3)
    light_intensity: tuple[float, float] = (0.35, 0.9)
    ambient: tuple[float, float] = (0.15, 0.45)
    #: How many of the strongest lights cast shadows (shadow maps; 0: no shadows), map size (px).
    shadow_lights: int = 1
    shadow_map_px: int = 320
    #: Depth noise sigma = depth_noise_mm + depth_noise_per_m * depth_m.
    depth_noise_mm: float = 1.0
    depth_noise_per_m: float = 1.0
    #: Fraction of isolated random pixels without depth.
    missing_fraction: float = 0.002
    #: Number of elliptic blobs without depth per image, and their radius range (pixels).
    missing_blobs: tuple[int, int] = (2, 6)
    blob_radius_px: tuple[float, float] = (3.0, 12.0)
    #: Grazing-angle dropout: where |cos(normal, ray)| < grazing_cos, depth is dropped with a
    #: probability rising linearly to grazing_dropout at cos = 0.
    grazing_cos: float = 0.2
    grazing_dropout: float = 0.8
    #: Probability of dropping the far pixel of a depth jump larger than edge_jump_mm.
    edge_dropout: float = 0.5
    edge_jump_mm: float = 20.0
    #: Sensor range; farther surfaces have no depth (they still appear in RGB).
    max_depth_mm: float = 3000.0
    #: Standard deviation of the RGB noise (8-bit levels).
    rgb_noise: float = 3.0
    #: depth_mm = png * depth_scale; 0.1 stores 0.1 mm units (max 6553.5 mm).
    depth_scale: float = 0.1
    #: Targets (test_targets_bop19.json) list the instances at least this visible.
    min_visib_fract: float = 0.3
    jpg_quality: int = 95
    seed: int = 0

    def intrinsics(self) -> np.ndarray:
        """The (3, 3) float64 K of the images."""
        if self.K is None:
            K = np.array(LMO_K, dtype=np.float64)
            K[0] *= self.width / 640.0
            K[1] *= self.height / 480.0
            return K
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    def validate(self) -> None:
        """Raise FloseInputError for impossible values (the first one found, in field order)."""
        self._check_image()
        self._check_counts()
        self._check_ranges()
        self._check_sensor()

    @staticmethod
    def _bad(field: str, problem: str, fix: str):
        raise FloseInputError(None, problem, fix, field=f"SynthConfig.{field}")

    def _check_image(self) -> None:
        bad = self._bad
        if int(self.width) < 16 or int(self.height) < 16:
            bad("width", f"image size {self.width} x {self.height} is too small", "use at least 16 x 16 pixels")
        K = self.intrinsics()
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9:
            bad("K", f"K = {K.ravel().tolist()} is not a pinhole K", "K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")

    def _check_counts(self) -> None:
        """Integer ranges: objects, distractors, lights and depth-hole blobs per image."""
        bad = self._bad
        for name in ("objects_per_image", "distractors_per_image", "lights_per_image", "missing_blobs"):
            lo, hi = getattr(self, name)
            if int(lo) < 0 or int(hi) < int(lo):
                bad(name, f"range {(lo, hi)} is not 0 <= lo <= hi", "give (lo, hi) with lo <= hi")
        if int(self.objects_per_image[0]) < 1:
            bad("objects_per_image", "scenes need at least one object", "use e.g. (3, 6)")
        if int(self.objects_per_image[1]) + int(self.distractors_per_image[1]) > 120:
            bad("objects_per_image", "more than 120 objects and distractors per scene", "use fewer")
        if int(self.lights_per_image[0]) < 1:
            bad("lights_per_image", "images need at least one light", "use e.g. (1, 3)")

    def _check_ranges(self) -> None:
        """Real-valued ranges, and the camera placement they allow."""
        bad = self._bad
        for name in ("camera_distance_mm", "elevation_deg", "light_intensity", "ambient", "blob_radius_px"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                bad(name, f"range {(lo, hi)} is not lo <= hi", "give (lo, hi) with lo <= hi")
        if self.camera_distance_mm[0] <= 50:
            bad("camera_distance_mm", f"distance {self.camera_distance_mm[0]} mm is too close", "use e.g. (450, 1100) mm")
        if not (0 < self.elevation_deg[0] and self.elevation_deg[1] < 90):
            bad("elevation_deg", f"elevation range {self.elevation_deg} must lie in (0, 90)", "the camera looks down at the table")

    def _check_sensor(self) -> None:
        """Scalars: depth encoding, noise levels, probabilities, shadows, JPEG quality, sensor range."""
        bad = self._bad
        if not (self.depth_scale > 0 and math.isfinite(self.depth_scale)):
            bad("depth_scale", f"depth_scale = {self.depth_scale} is not positive", "0.1 stores 0.1 mm units, 1.0 mm")
        if not (0.0 <= self.min_visib_fract <= 1.0):
            bad("min_visib_fract", f"{self.min_visib_fract} is not in [0, 1]", "BOP 2019 uses 0.1; default 0.3")
        for name in ("depth_noise_mm", "depth_noise_per_m", "missing_fraction", "grazing_cos", "grazing_dropout",
                     "edge_dropout", "rgb_noise", "cluster_width_mm", "max_gap_mm", "stable_pose_prob", "min_centres_inside"):
            v = float(getattr(self, name))
            if not (v >= 0 and math.isfinite(v)):
                bad(name, f"{name} = {v} must be >= 0", "use a non-negative value")
        for name in ("missing_fraction", "grazing_dropout", "edge_dropout", "stable_pose_prob", "min_centres_inside"):
            if float(getattr(self, name)) > 1:
                bad(name, f"{name} = {getattr(self, name)} is a probability > 1", "use a value in [0, 1]")
        if int(self.shadow_lights) < 0 or int(self.shadow_map_px) < 16:
            bad("shadow_map_px", f"shadow_lights = {self.shadow_lights}, shadow_map_px = {self.shadow_map_px}",
                "shadow_lights >= 0 (0: no shadows), shadow_map_px >= 16")
        if not (1 <= int(self.jpg_quality) <= 100):
            bad("jpg_quality", f"jpg_quality = {self.jpg_quality} is not in 1..100", "95 is typical")
        if not (self.max_depth_mm > 0):
            bad("max_depth_mm", f"max_depth_mm = {self.max_depth_mm}", "the sensor range in mm, e.g. 3000")
