"""Synthetic BOP datasets: cluttered table-top RGB-D scenes with exact ground truth.

:func:`generate_dataset` writes a complete BOP dataset (``docs/bop_datasets_format.md`` of the
BOP toolkit) that :class:`flose.io.bop.BopDataset` reads::

    OUT/camera.json  OUT/test_targets_bop19.json  OUT/synth_config.json
    OUT/models/obj_XXXXXX.ply + models_info.json
    OUT/SPLIT/SCENE/scene_camera.json  scene_gt.json  scene_gt_info.json
                    rgb/IMID.jpg (train*) | .png (others)   depth/IMID.png (uint16)
                    mask/IMID_GTID.png  mask_visib/IMID_GTID.png

A scene is one arrangement, many views (as in BOP). The objects rest on a textured table (a
finite rectangle above a floor; procedural noise / tile / wood-like textures, mip-mapped): each
gets a random rotation, biased to stable poses (a bounding-box face down), and is lowered until
its lowest vertex touches the table; the objects are packed into a cluster about
``cluster_width_mm`` wide (footprints do not overlap, gaps of 0..``max_gap_mm``), so they occlude
each other. Primitive distractors (boxes, cylinders, spheres, capsules, cones with random vertex
colours) stand among them: rendered, occluding and casting shadows, but not annotated. Every
image moves the camera (random azimuth, elevation, distance and a little roll, ``look_at`` the
cluster; every annotated centre in front of the camera, most inside the image) and draws new
lights (1-3 directional lights and an ambient term; the strongest casts shadows through a
shadow map), RGB noise and depth-sensor artefacts.

Per image every object and distractor is ray cast once, alone, inside its projected bounding
sphere (:func:`flose.geometry.camera.sphere_bbox`; :class:`flose.geometry.render.Renderer`); the
table and floor are intersected analytically. The images are composited by z-buffer here, and
each object's own depth is what its silhouette mask (``mask/``) and the BOP 2019 visibility
test need, so nothing is cast twice. Shading (Lambert + ambient as in the renderer, plus a weak
Blinn-Phong highlight) is evaluated only on the pixels that survive the z-test.

Sensor model: Gaussian depth noise ``sigma = depth_noise_mm + depth_noise_per_m * z / 1000``;
no depth (0) in random elliptic blobs (half of them on annotated objects), at grazing angles,
on the far side of depth discontinuities, at a few random pixels and beyond ``max_depth_mm``;
quantised to ``uint16`` with ``depth_scale`` (depth_mm = png * depth_scale).

``scene_gt_info.json`` follows ``bop_toolkit/scripts/calc_gt_info.py``: ``px_count_all`` counts
the silhouette inside the image, ``px_count_valid`` the silhouette pixels with sensor depth,
``px_count_visib`` the visible ones -- a silhouette pixel is visible if its rendered distance
minus the sensor's distance is at most 15 mm, or the sensor has no depth there (``bop19`` mode;
distances along the ray, as the toolkit compares them) -- and ``bbox_obj`` is the box of the
whole silhouette, extending beyond the image for truncated objects (the toolkit renders a padded
image); ``bbox_visib`` is the box of ``mask_visib``. Every object of the scene is annotated in
every image (BOP lists out-of-view instances too, with ``visib_fract`` 0).

Deterministic: same seed and config => the same bytes. Each scene and each image has its own
sub-seed ``(seed, crc32(split), scene_id, ...)``, so splits and scenes differ, and a split comes
out the same whichever other splits are generated with it.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError
from flose.geometry.camera import pixel_rays, sphere_bbox
from flose.geometry.mesh import compute_model_info, model_color_at
from flose.geometry.render import Light, Renderer, shade_pixels
from flose.geometry.rigid import axis_angle_to_R, look_at, random_rotation
from flose.io.bop import gt_to_json, model_info_to_json, parse_models_info
from flose.io.files import atomic_write_bytes, encode_png, read_json, write_json
from flose.io.mesh import load_mesh, save_ply
from flose.synth.objects import builtin_objects
from flose.types import Camera, ObjectModel, Symmetries

__all__ = ["SynthConfig", "generate_dataset", "LMO_K"]

#: Intrinsics of LM-O (BOP ``lmo/camera.json``), for a 640 x 480 image.
LMO_K = ((572.4114, 0.0, 325.2611), (0.0, 573.57043, 242.04899), (0.0, 0.0, 1.0))

#: Visibility tolerance of ``calc_gt_info.py`` (``delta = 15`` mm).
VISIB_DELTA_MM = 15.0

#: Renderer keys of the distractor meshes (object ids are small positive integers).
_DISTRACTOR_KEY0 = 1_000_000

_PLY_NAME = re.compile(r"^obj_(\d+)\.ply$", re.IGNORECASE)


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
        """Raise FloseInputError for impossible values."""
        def bad(field, problem, fix):
            raise FloseInputError(None, problem, fix, field=f"SynthConfig.{field}")

        if int(self.width) < 16 or int(self.height) < 16:
            bad("width", f"image size {self.width} x {self.height} is too small", "use at least 16 x 16 pixels")
        K = self.intrinsics()
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9:
            bad("K", f"K = {K.ravel().tolist()} is not a pinhole K", "K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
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
        for name in ("camera_distance_mm", "elevation_deg", "light_intensity", "ambient", "blob_radius_px"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                bad(name, f"range {(lo, hi)} is not lo <= hi", "give (lo, hi) with lo <= hi")
        if self.camera_distance_mm[0] <= 50:
            bad("camera_distance_mm", f"distance {self.camera_distance_mm[0]} mm is too close", "use e.g. (450, 1100) mm")
        if not (0 < self.elevation_deg[0] and self.elevation_deg[1] < 90):
            bad("elevation_deg", f"elevation range {self.elevation_deg} must lie in (0, 90)", "the camera looks down at the table")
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


# --------------------------------------------------------------------------------------------- random
def _rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFFFFFF, *[int(k) for k in keys]]))


def _split_key(split: str) -> int:
    return zlib.crc32(split.encode("utf-8"))


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    import colorsys

    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v), dtype=np.float64)


def _Rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------- assets
@dataclass
class _Asset:
    """A renderable mesh: renderer key, the model, its bounding sphere (model frame)."""

    key: int
    obj_id: int  # 0 for distractors
    model: ObjectModel
    centre: np.ndarray
    radius: float
    verts: np.ndarray  # vertices used for placement (all of them, or a subsample)
    gloss: float = 0.0  # in [0, 1): strength/sharpness of the highlight, fixed per asset

    @classmethod
    def of(cls, key: int, obj_id: int, model: ObjectModel, max_verts: int = 20000) -> "_Asset":
        V = np.asarray(model.vertices, dtype=np.float64)
        centre = 0.5 * (V.min(0) + V.max(0))
        radius = float(np.sqrt(((V - centre) ** 2).sum(1).max())) + 0.5
        verts = V
        if len(V) > max_verts:  # deterministic subsample (placement only needs the hull roughly)
            verts = V[np.linspace(0, len(V) - 1, max_verts).astype(np.int64)]
            verts = np.concatenate([verts, V[np.argmin(V, 0)], V[np.argmax(V, 0)]])
        gloss = (int(key) * 2654435761 % 1000) / 1000.0
        return cls(key=key, obj_id=obj_id, model=model, centre=centre, radius=radius, verts=verts, gloss=gloss)


def _distractor_model(rng: np.random.Generator, key: int) -> ObjectModel:
    import trimesh

    kind = int(rng.integers(5))
    if kind == 0:
        ext = rng.uniform(30, 140, 3)
        if rng.random() < 0.4:  # flat box (a book)
            ext = np.array([rng.uniform(60, 180), rng.uniform(50, 140), rng.uniform(12, 45)])
        mesh = trimesh.creation.box(extents=ext)
        mesh = mesh.subdivide().subdivide()
    elif kind == 1:
        mesh = trimesh.creation.cylinder(radius=rng.uniform(15, 50), height=rng.uniform(30, 160), sections=32)
    elif kind == 2:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(20, 60))
    elif kind == 3:
        mesh = trimesh.creation.capsule(height=rng.uniform(20, 110), radius=rng.uniform(12, 35), count=[24, 24])
    else:
        mesh = trimesh.creation.cone(radius=rng.uniform(20, 60), height=rng.uniform(40, 140), sections=32)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    c1 = _hsv_to_rgb(rng.random(), rng.uniform(0.2, 0.9), rng.uniform(0.3, 0.95))
    c2 = _hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.9), rng.uniform(0.2, 0.95))
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    proj = (V - V.mean(0)) @ d
    freq = rng.uniform(0.0, 0.08)
    w = (np.sin(proj * freq * 2 * np.pi) > 0) if freq > 0.02 else (proj > 0)
    col = np.where(w[:, None], c1, c2) * 255.0 + rng.normal(0, 8, size=(len(V), 3))
    colors = np.clip(np.round(col), 0, 255).astype(np.uint8)
    return ObjectModel(obj_id=key, vertices=V, faces=F, vertex_colors=colors)


# --------------------------------------------------------------------------------------------- textures
class _PlaneTexture:
    """Procedural albedo of a horizontal plane, baked once per scene into an (n, n, 3) float32 map
    of ``tile_mm / n`` mm texels that tiles the plane seamlessly (every pattern is periodic in the
    tile); looked up per pixel by nearest texel, one gather per pixel.

    Patterns: smooth two-octave value noise, checker tiles, or wood-like wavy stripes.
    """

    def __init__(self, rng: np.random.Generator, tile_mm: float, n: int, dark: bool = False):
        kind = int(rng.integers(3))  # 0 noise, 1 checker, 2 stripes
        v = rng.uniform(0.25, 0.6) if dark else rng.uniform(0.35, 0.9)
        c1 = _hsv_to_rgb(rng.random(), rng.uniform(0.05, 0.6), v)
        if rng.random() < 0.5:
            c2 = c1 * rng.uniform(0.45, 0.85)
        else:
            c2 = _hsv_to_rgb(rng.random(), rng.uniform(0.05, 0.6), rng.uniform(0.25, 0.9))
        self.tile, self.n = float(tile_mm), int(n)
        if self.n & (self.n - 1):
            raise ValueError("texture size must be a power of two")
        self.texel = self.tile / self.n
        c = (np.arange(self.n) + 0.5) / self.n  # texel centres in tile units [0, 1)
        X, Y = c[:, None], c[None, :]
        mix = rng.uniform(0.15, 0.45)
        noise = ((1 - mix) * self._noise(rng, c, self.tile / rng.uniform(80.0, 300.0))
                 + mix * self._noise(rng, c, self.tile / rng.uniform(6.0, 25.0)))
        if kind == 0:
            t = noise
        elif kind == 1:
            cells = 2 * max(1, int(round(self.tile / rng.uniform(30.0, 120.0) / 2)))
            t = 0.8 * ((np.floor(X * cells) + np.floor(Y * cells)) % 2) + 0.2 * noise
        else:
            k = self.tile / rng.uniform(8.0, 40.0)
            th = rng.uniform(0, np.pi)
            k1, k2 = int(round(k * math.cos(th))), int(round(k * math.sin(th)))
            t = 0.5 + 0.5 * np.sin(2 * np.pi * (k1 * X + k2 * Y + 3.0 * noise))
            t = 0.75 * t + 0.25 * noise
        img = (c1[None, None] + (c2 - c1)[None, None] * t[..., None]).astype(np.float32)
        # mip pyramid (2x2 box averages), concatenated: level l has n >> l texels per side
        levels, self.offsets, off = [], [], 0
        while True:
            levels.append(img.reshape(-1, 3))
            self.offsets.append(off)
            off += img.shape[0] * img.shape[1]
            if img.shape[0] <= 8:
                break
            img = 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])
        self.map = np.concatenate(levels, axis=0)
        self.offsets = np.array(self.offsets, dtype=np.int64)

    @staticmethod
    def _noise(rng, c: np.ndarray, cells_per_tile: float) -> np.ndarray:
        """Periodic value noise on the (n, n) texel grid with texel centres ``c`` (tile units):
        smoothstep-bilinear over a random (G, G) lattice, interpolated separably (rows, then columns)."""
        G = max(2, int(round(cells_per_tile)))
        grid = rng.random((G, G)).astype(np.float32)
        u = c * G
        i0 = np.floor(u)
        f = (u - i0).astype(np.float32)
        f = f * f * (3 - 2 * f)
        i0 = i0.astype(np.int64) % G
        i1 = (i0 + 1) % G
        A = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]  # (n, G): along x
        return A[:, i0] * (1 - f)[None] + A[:, i1] * f[None]  # (n, n): along y

    def lookup(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) float32 in [0, 1] at world (x, y) mm, from the mip level whose texels are
        about ``footprint`` (N,) mm (a pixel's size on the plane): no aliasing far away."""
        lvl = np.clip(np.rint(np.log2(np.maximum(footprint, np.float32(1e-6)) * np.float32(1.0 / self.texel))),
                      0, len(self.offsets) - 1).astype(np.int32)
        n = np.int32(self.n) >> lvl  # powers of two: "% n" is "& (n - 1)", also for negative i
        inv = np.float32(1.0 / self.texel) / (np.int32(1) << lvl).astype(np.float32)
        i = np.floor(x * inv).astype(np.int32) & (n - 1)
        j = np.floor(y * inv).astype(np.int32) & (n - 1)
        return np.take(self.map, self.offsets[lvl] + (i * n + j), axis=0)


# --------------------------------------------------------------------------------------------- scenes
@dataclass
class _Placed:
    asset: _Asset
    R: np.ndarray  # model -> world
    t: np.ndarray  # mm
    gt: bool


@dataclass
class _Scene:
    placed: list
    table_tex: _PlaneTexture
    floor_tex: _PlaneTexture
    table_R: np.ndarray  # world xy -> table-rectangle frame (2x2)
    table_c: np.ndarray  # (2,) centre of the table rectangle
    table_half: np.ndarray  # (2,) half extents
    floor_z: float
    bg: tuple  # background colours (top, bottom) and noise level
    target: np.ndarray  # (3,) world point the cameras look at


def _rest_rotation(rng: np.random.Generator, p_stable: float) -> np.ndarray:
    if rng.random() >= p_stable:
        return random_rotation(rng)
    a = int(rng.integers(3))
    s = 1.0 if rng.random() < 0.5 else -1.0
    u = np.zeros(3)
    u[a] = s  # this model axis points up
    ez = np.array([0.0, 0.0, 1.0])
    c = float(u @ ez)
    if c > 0.999:
        R0 = np.eye(3)
    elif c < -0.999:
        R0 = axis_angle_to_R([1.0, 0.0, 0.0], np.pi)
    else:
        R0 = axis_angle_to_R(np.cross(u, ez), math.acos(c))
    tilt_axis = np.array([math.cos(rng.uniform(0, 2 * np.pi)), 0.0, 0.0])
    tilt_axis[1] = math.sqrt(max(0.0, 1 - tilt_axis[0] ** 2))
    tilt = axis_angle_to_R(tilt_axis, math.radians(rng.normal(0.0, 3.0)))
    return _Rz(rng.uniform(0, 2 * np.pi)) @ tilt @ R0


_CELL_MM = 5.0


def _unit2(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _footprint(xy: np.ndarray):
    """Footprint of points (N, 2) mm around the origin on a grid of _CELL_MM cells: the convex hull,
    grown by about one cell. Returns (lower cell index (2,), (a, b) bool mask)."""
    from scipy.spatial import ConvexHull, QhullError

    lo = np.floor(xy.min(0) / _CELL_MM).astype(int) - 1
    hi = np.ceil(xy.max(0) / _CELL_MM).astype(int) + 1
    cx = (np.arange(lo[0], hi[0]) + 0.5) * _CELL_MM
    cy = (np.arange(lo[1], hi[1]) + 0.5) * _CELL_MM
    X, Y = np.meshgrid(cx, cy, indexing="ij")
    try:
        hull = xy[ConvexHull(xy).vertices]  # counter-clockwise
    except (QhullError, ValueError):
        return lo, np.ones(X.shape, dtype=bool)
    inside = np.ones(X.shape, dtype=bool)
    for a, b in zip(hull, np.roll(hull, -1, axis=0)):
        e = b - a
        nrm = np.hypot(*e)
        if nrm < 1e-9:
            continue
        dist = (e[0] * (Y - a[1]) - e[1] * (X - a[0])) / nrm  # > 0 on the inner (left) side
        inside &= dist >= -_CELL_MM
    return lo, inside


class _Occupancy:
    """Which table cells (of _CELL_MM) are covered by the footprints placed so far."""

    def __init__(self, half_mm: float = 3000.0):
        self.n0 = int(half_mm / _CELL_MM)
        self.grid = np.zeros((2 * self.n0, 2 * self.n0), dtype=bool)

    def _slices(self, fp, pos):
        lo, m = fp
        o = np.round(np.asarray(pos) / _CELL_MM).astype(int) + lo + self.n0
        if (o < 0).any() or (o + m.shape > self.grid.shape).any():
            return None
        return (slice(o[0], o[0] + m.shape[0]), slice(o[1], o[1] + m.shape[1]))

    def free(self, fp, pos) -> bool:
        sl = self._slices(fp, pos)
        return sl is not None and not (self.grid[sl] & fp[1]).any()

    def add(self, fp, pos) -> None:
        sl = self._slices(fp, pos)
        if sl is not None:
            self.grid[sl] |= fp[1]


def _make_scene(rng: np.random.Generator, cfg: SynthConfig, assets: list[_Asset], renderer: Renderer) -> _Scene:
    n_obj = int(rng.integers(cfg.objects_per_image[0], cfg.objects_per_image[1] + 1))
    n_dis = int(rng.integers(cfg.distractors_per_image[0], cfg.distractors_per_image[1] + 1))
    # objects: without replacement as far as possible, then with replacement (a user's single model)
    order = list(rng.permutation(len(assets)))
    while len(order) < n_obj:
        order.append(int(rng.integers(len(assets))))
    chosen = [(assets[int(i)], True) for i in order[:n_obj]]
    for k in range(n_dis):
        key = _DISTRACTOR_KEY0 + k
        m = _distractor_model(rng, key)
        renderer.add_model(m)
        chosen.append((_Asset.of(key, 0, m), False))

    placed: list[_Placed] = []
    occ = _Occupancy()
    R_cl = 0.5 * cfg.cluster_width_mm
    for asset, is_gt in chosen:
        R = _rest_rotation(rng, cfg.stable_pose_prob)
        pts = asset.verts @ R.T
        lo, hi = pts.min(0), pts.max(0)
        f = 0.5 * (lo[:2] + hi[:2])
        fp = _footprint(pts[:, :2] - f)
        # packing: from a random point of the inner cluster disc walk outwards along a random
        # direction to the first free spot, plus a random gap; objects end up touching or close,
        # so they occlude each other from most views
        start = R_cl * 0.5 * math.sqrt(rng.random()) * _unit2(rng.uniform(0, 2 * np.pi))
        direction = _unit2(rng.uniform(0, 2 * np.pi))
        gap = rng.uniform(0.0, cfg.max_gap_mm)
        pos = None
        r = 0.0
        while r < 2000.0:
            p = start + r * direction
            if occ.free(fp, p):
                pos = start + (r + gap) * direction
                if not occ.free(fp, pos):
                    pos = p
                break
            r += _CELL_MM
        if pos is None:
            pos = start
        occ.add(fp, pos)
        t = np.array([pos[0] - f[0], pos[1] - f[1], -lo[2]])
        placed.append(_Placed(asset, R, t, is_gt))

    gt_pos = np.array([(pl.R @ pl.asset.centre + pl.t) for pl in placed if pl.gt])
    target = gt_pos.mean(0)
    target[2] = max(0.0, float(np.median(gt_pos[:, 2])) * 0.7)
    # table rectangle containing the cluster, floor below it
    ext = max(float(np.abs(gt_pos[:, :2] - target[:2]).max()) + 150.0, 300.0)
    half = np.array([rng.uniform(ext, ext + 700.0), rng.uniform(ext, ext + 500.0)])
    ang = rng.uniform(0, np.pi)
    Rt = np.array([[math.cos(ang), math.sin(ang)], [-math.sin(ang), math.cos(ang)]])
    shift = np.array([rng.uniform(-1, 1) * (half[0] - ext), rng.uniform(-1, 1) * (half[1] - ext)])
    centre = target[:2] + Rt.T @ shift
    top = _hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.4), rng.uniform(0.3, 0.9))
    bottom = _hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.4), rng.uniform(0.2, 0.8))
    return _Scene(placed=placed, table_tex=_PlaneTexture(rng, 2560.0, 1024),
                  floor_tex=_PlaneTexture(rng, 3072.0, 512, dark=True), table_R=Rt,
                  table_c=centre, table_half=half, floor_z=-rng.uniform(650.0, 800.0),
                  bg=(top, bottom, rng.uniform(0.01, 0.05)), target=target)


def _sample_camera(rng: np.random.Generator, cfg: SynthConfig, scene: _Scene, K: np.ndarray):
    """World -> camera (R, t) looking at the cluster; all spheres in front, most centres inside."""
    W, H = int(cfg.width), int(cfg.height)
    centres = np.array([pl.R @ pl.asset.centre + pl.t for pl in scene.placed])
    radii = np.array([pl.asset.radius for pl in scene.placed])
    is_gt = np.array([pl.gt for pl in scene.placed])
    best, best_score = None, -1.0
    for _ in range(80):
        dist = rng.uniform(*cfg.camera_distance_mm)
        el = math.radians(rng.uniform(*cfg.elevation_deg))
        az = rng.uniform(0, 2 * np.pi)
        tgt = scene.target + np.array([rng.normal(0, 25.0), rng.normal(0, 25.0), 0.0])
        eye = tgt + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R, t = look_at(eye, tgt, up=(0.0, 0.0, 1.0))
        R = _Rz(math.radians(rng.uniform(-cfg.roll_deg, cfg.roll_deg))) @ R
        t = -R @ eye
        pc = centres @ R.T + t
        if (pc[:, 2] - radii < 30.0).any():
            continue
        uv = pc[is_gt, :2] / pc[is_gt, 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)).mean()
        if inside >= cfg.min_centres_inside:
            return R, t
        if inside > best_score:
            best, best_score = (R, t), inside
    if best is None:  # pathological configuration: look from the farthest distance straight-ish down
        eye = scene.target + np.array([1.0, 0.0, 3.0]) / math.sqrt(10.0) * max(cfg.camera_distance_mm[1], 2000.0)
        R, t = look_at(eye, scene.target, up=(0.0, 0.0, 1.0))
        best = (R, t)
    return best


def _sample_lights(rng: np.random.Generator, cfg: SynthConfig, R_w2c: np.ndarray) -> list[Light]:
    n = int(rng.integers(cfg.lights_per_image[0], cfg.lights_per_image[1] + 1))
    amb = float(rng.uniform(*cfg.ambient))
    lights = []
    for _ in range(n):
        el = math.radians(rng.uniform(25.0, 85.0))
        az = rng.uniform(0, 2 * np.pi)
        to_light = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        inten = float(rng.uniform(*cfg.light_intensity)) / math.sqrt(n)
        lights.append(Light(direction=R_w2c @ (-to_light), intensity=inten, ambient=amb))
    return lights


def _apply_T(P: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Rows ``M @ p`` of points P (N, 3) (einsum: no BLAS threads for a 3x3 matrix)."""
    return np.einsum("ij,nj->ni", M, P)


def _bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP ``calc_2d_bbox``: [x, y, w, h] with w = x_max - x_min; [-1] * 4 when empty."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


@dataclass
class _ShadowMap:
    """Depth map of the scene seen from a directional light (a far pinhole light camera)."""

    smap: np.ndarray  # (S, S) float32 z in the light camera, inf = nothing
    f: float
    R_lc: np.ndarray  # camera -> light camera
    t_lc: np.ndarray
    to_light: np.ndarray  # (3,) unit, camera frame
    d_w: np.ndarray  # (3,) light direction (from the light) in the world
    texel: float  # mm per shadow-map texel near the cluster

    def lit(self, p: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(N,) float32 in [0, 1]: how lit the camera-frame points p (N, 3) mm with unit normals
        n (N, 3) (or one (3,)) are. Normal-offset and slope-scaled bias against shadow acne;
        2 x 2 percentage-closer filtering for soft texel edges."""
        S = self.smap.shape[0]
        n = np.broadcast_to(np.asarray(n, dtype=np.float32), p.shape)
        nl = np.clip(n @ self.to_light.astype(np.float32), 0.0, 1.0)
        q = p.astype(np.float32) + n * np.float32(1.5 * self.texel)
        ql = _apply_T(q, self.R_lc.astype(np.float32)) + self.t_lc.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            iz = np.float32(self.f) / ql[:, 2]
            uf = ql[:, 0] * iz + np.float32(0.5 * S - 0.5)  # texel index coordinates (centres at integers)
            vf = ql[:, 1] * iz + np.float32(0.5 * S - 0.5)
        out = np.ones(len(p), dtype=np.float32)
        idx = np.flatnonzero((uf > -1) & (uf < S) & (vf > -1) & (vf < S) & (nl > 0))
        if len(idx) == 0:
            return out
        uq, vq = uf[idx], vf[idx]
        u0, v0 = np.floor(uq), np.floor(vq)
        fu, fv = uq - u0, vq - v0
        tan = np.minimum(np.sqrt(np.maximum(1 - nl[idx] ** 2, 0)) / np.maximum(nl[idx], 0.05), 10.0)
        zt = ql[idx, 2] - np.float32(2.0) - np.float32(self.texel) * (1 + tan)
        Sp = S + 2
        sp = np.pad(self.smap, 1, constant_values=np.inf).ravel()  # a lit border
        base = (v0.astype(np.int64) + 1) * Sp + (u0.astype(np.int64) + 1)
        out[idx] = ((1 - fu) * (1 - fv) * (sp[base] >= zt) + fu * (1 - fv) * (sp[base + 1] >= zt)
                    + (1 - fu) * fv * (sp[base + Sp] >= zt) + fu * fv * (sp[base + Sp + 1] >= zt))
        return out


# --------------------------------------------------------------------------------------------- one image
class _ImageMaker:
    def __init__(self, cfg: SynthConfig, renderer: Renderer):
        self.cfg = cfg
        self.renderer = renderer
        self.W, self.H = int(cfg.width), int(cfg.height)
        self.K = cfg.intrinsics()
        ys, xs = np.mgrid[0:self.H, 0:self.W]
        self.rays = pixel_rays(self.K, xs, ys)  # (H, W, 3), z = 1
        self.f_mean = 0.5 * (self.K[0, 0] + self.K[1, 1])
        self.du = self.rays[0:1, :, 0].astype(np.float32)  # (1, W): x / z of the pixel rays
        self.dv = self.rays[:, 0:1, 1].astype(np.float32)  # (H, 1): y / z
        self.raynorm = np.linalg.norm(self.rays, axis=2).astype(np.float32)  # distance = z * raynorm
        self.view = -self.rays / self.raynorm[..., None]  # unit vectors towards the camera
        Kp = self.K.copy()
        Kp[0, 2] += self.W
        Kp[1, 2] += self.H
        self.K_pad = Kp  # the toolkit's padded render: image shifted by (W, H) in a 3W x 3H canvas

    def _affine(self, c) -> np.ndarray:
        """(H, W) float32 ``c . ray`` for the pixel rays ``(du, dv, 1)``, by broadcasting."""
        return float(c[0]) * self.du + float(c[1]) * self.dv + np.float32(c[2])

    def make(self, scene: _Scene, rng: np.random.Generator):
        cfg, W, H, K = self.cfg, self.W, self.H, self.K
        R_wc, t_wc = _sample_camera(rng, cfg, scene, K)
        lights = _sample_lights(rng, cfg, R_wc)

        # ---- planes (table rectangle at z = 0, floor below), analytically; everything is an
        # affine function of (u, v) over z, so it is computed with (1, W) and (H, 1) broadcasts
        n_c = R_wc[:, 2]  # world +z in the camera frame
        denom = self._affine(n_c)  # n_c . ray
        Rt = R_wc.T
        qx = self._affine(Rt[0])  # world x of the ray direction
        qy = self._affine(Rt[1])
        b = Rt @ t_wc
        cam_z = -float(b[2])  # camera centre height in the world
        zbuf = np.full((H, W), np.inf, dtype=np.float32)
        owner = np.full((H, W), -3, dtype=np.int8)  # -3 background, -2 floor, -1 table, k >= 0 item
        plane_xy = {}
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for code, z0 in ((-2, scene.floor_z), (-1, 0.0)):
                if cam_z <= z0:
                    continue
                zz = np.float32(float(n_c @ t_wc) + z0) / denom  # n_c . x_c = n_c . t + z0 on world z = z0
                ok = zz > 1.0  # NaN/inf compare False
                x = zz * qx - np.float32(b[0])
                y = zz * qy - np.float32(b[1])
                if code == -1:
                    lx = x - np.float32(scene.table_c[0])
                    ly = y - np.float32(scene.table_c[1])
                    tr = [float(v) for v in scene.table_R.ravel()]
                    ok &= np.abs(tr[0] * lx + tr[1] * ly) <= float(scene.table_half[0])
                    ok &= np.abs(tr[2] * lx + tr[3] * ly) <= float(scene.table_half[1])
                zbuf[ok] = zz[ok]  # the table (z = 0) is always nearer than the floor below it
                owner[ok] = code
                plane_xy[code] = (x, y)

        # ---- items, each cast once inside its projected bounding sphere
        renders = []
        for k, pl in enumerate(scene.placed):
            R = R_wc @ pl.R
            t = R_wc @ pl.t + t_wc
            c = R @ pl.asset.centre + t
            if pl.gt:
                win = sphere_bbox(c, pl.asset.radius, self.K_pad, 3 * W, 3 * H)
                if win is not None:
                    win = (win[0] - W, win[1] - H, win[2] - W, win[3] - H)
            else:
                win = sphere_bbox(c, pl.asset.radius, K, W, H)
            if win is None:
                renders.append(None)
                continue
            out = self.renderer.render(K, W, H, [(pl.asset.key, R, t)], window=win, want_geometry=False)
            x0, y0, x1, y1 = win
            d = out.depth
            bbox_obj = None
            if pl.gt:
                yy, xx = np.nonzero(d > 0)
                bbox_obj = _bbox(xx + x0, yy + y0)
            cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
            if cx0 >= cx1 or cy0 >= cy1:
                renders.append(dict(R=R, t=t, sl=None, bbox_obj=bbox_obj))
                continue
            ls = (slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0))
            sl = (slice(cy0, cy1), slice(cx0, cx1))
            d_in = d[ls]
            renders.append(dict(R=R, t=t, sl=sl, d=d_in, face=out.face[ls], bary=out.bary[ls], normal=out.normal_cam[ls],
                                bbox_obj=bbox_obj))
            sub_z = zbuf[sl]
            closer = (d_in > 0) & (d_in < sub_z)
            sub_z[closer] = d_in[closer]
            owner[sl][closer] = k

        # ---- shading of the surviving pixels (colour planes (3, H*W): flat 1-D scatters are fast)
        rgbp = np.zeros((3, H * W), dtype=np.float32)
        cosf = np.ones(H * W, dtype=np.float32)  # |cos(normal, ray)|, for grazing-angle dropout
        cos_plane = (np.abs(denom) / self.raynorm).ravel()
        smaps = self._shadow_maps(scene, lights, R_wc, t_wc)
        amb = max(l.ambient for l in lights)
        zf, of = zbuf.ravel(), owner.ravel()
        viewf = self.view.reshape(-1, 3)
        raysf = self.rays.reshape(-1, 3)
        n_up = n_c.astype(np.float32)
        for code, tex in ((-2, scene.floor_tex), (-1, scene.table_tex)):
            if code not in plane_xy:
                continue
            idx = np.flatnonzero(of == code)
            if len(idx):
                x, y = plane_xy[code]
                xq, yq = x.ravel()[idx], y.ravel()[idx]
                p = np.take(raysf, idx, axis=0) * zf[idx][:, None]
                light = np.full(len(idx), amb, dtype=np.float32)
                for i, l in enumerate(lights):  # the plane normal is constant: n . l per light
                    nl = max(0.0, float(-np.asarray(l.direction) @ n_c / np.linalg.norm(l.direction)))
                    if nl <= 0:
                        continue
                    lit = 1.0
                    if smaps[i] is not None:
                        lit = smaps[i].lit(p, n_up)
                        if code == -2:  # the table shadows the floor (ray to the light through the rectangle)
                            lit = lit * ~self._under_table(scene, xq, yq, smaps[i].d_w)
                    light += np.float32(l.intensity * nl) * lit
                cp = cos_plane[idx]
                foot = zf[idx] / (np.float32(self.f_mean) * np.maximum(cp, np.float32(1e-3)))  # mm per pixel (long axis)
                alb = tex.lookup(xq, yq, foot)
                for c in range(3):
                    rgbp[c, idx] = alb[:, c] * light
                cosf[idx] = cp
        for k, r in enumerate(renders):
            if r is None or r["sl"] is None:
                continue
            sl = r["sl"]
            sel = owner[sl] == k
            if not sel.any():
                continue
            yy, xx = np.nonzero(sel)
            pix = (yy + sl[0].start) * W + (xx + sl[1].start)
            p_cam = np.take(raysf, pix, axis=0) * zf[pix][:, None]
            pl = scene.placed[k]
            face = r["face"][sel]
            alb = model_color_at(pl.asset.model, face, r["bary"][sel].astype(np.float64))
            view = np.take(viewf, pix, axis=0).astype(np.float32)
            nrm = r["normal"][sel].astype(np.float32)
            nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm)), np.float32(1e-12))[:, None]
            ndv = np.einsum("ij,ij->i", nrm, view)
            nrm[ndv < 0] *= -1  # face the camera (open meshes, back faces)
            lit_k = [None if sm is None else sm.lit(p_cam, nrm) for sm in smaps]
            g = pl.asset.gloss
            col = shade_pixels(alb, nrm, view, lights, ks=0.05 + 0.25 * g, shininess=10 + 50 * g, lit=lit_k)
            for c in range(3):
                rgbp[c, pix] = col[:, c]
            cosf[pix] = np.abs(ndv)
        bg = np.flatnonzero(of == -3)
        if len(bg):
            top, bottom, lvl = scene.bg
            a = (bg // W).astype(np.float32) / np.float32(max(H - 1, 1))
            shade = 1 + np.float32(lvl) * rng.standard_normal(len(bg), dtype=np.float32)
            for c in range(3):
                rgbp[c, bg] = (np.float32(top[c]) * (1 - a) + np.float32(bottom[c]) * a) * shade
        rgb = np.ascontiguousarray(rgbp.reshape(3, H, W).transpose(1, 2, 0))
        cosv = cosf.reshape(H, W)
        rgb_u8 = self._camera_rgb(rgb, rng)

        # ---- depth sensor
        clean = np.where(np.isfinite(zbuf), zbuf, 0.0)
        depth_png = self._sensor_depth(clean, cosv, owner, scene, rng)
        sensor = depth_png.astype(np.float32) * np.float32(cfg.depth_scale)  # what read_depth returns

        # ---- annotations
        gts, infos, masks = [], [], []
        for k, pl in enumerate(scene.placed):
            if not pl.gt:
                continue
            r = renders[k]
            if r is None:  # whole sphere outside the padded canvas: still annotated, as BOP does
                R = R_wc @ pl.R
                t = R_wc @ pl.t + t_wc
                r = dict(R=R, t=t, sl=None, bbox_obj=[-1, -1, -1, -1])
            gts.append(gt_to_json(pl.asset.obj_id, r["R"], r["t"]))
            mask = np.zeros((H, W), dtype=bool)
            visib = np.zeros((H, W), dtype=bool)
            if r["sl"] is not None:
                sl, d_in = r["sl"], r["d"]
                sil = d_in > 0
                s_in = sensor[sl]
                rn = self.raynorm[sl].astype(np.float32)
                diff = d_in * rn - s_in * rn
                vis = sil & ((diff <= VISIB_DELTA_MM) | (s_in == 0))
                mask[sl] = sil
                visib[sl] = vis
                n_all = int(sil.sum())
                n_valid = int((sil & (s_in > 0)).sum())
                n_vis = int(vis.sum())
            else:
                n_all = n_valid = n_vis = 0
            vy, vx = np.nonzero(visib)
            infos.append({
                "bbox_obj": r["bbox_obj"] if r["bbox_obj"] is not None else [-1, -1, -1, -1],
                "bbox_visib": _bbox(vx, vy),
                "px_count_all": n_all,
                "px_count_valid": n_valid,
                "px_count_visib": n_vis,
                "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
            })
            masks.append((mask, visib))
        cam_entry = {
            "cam_K": [float(v) for v in K.reshape(9)],
            "depth_scale": float(cfg.depth_scale),
            "cam_R_w2c": [float(v) for v in R_wc.reshape(9)],
            "cam_t_w2c": [float(v) for v in np.asarray(t_wc).reshape(3)],
        }
        return rgb_u8, depth_png, cam_entry, gts, infos, masks

    @staticmethod
    def _under_table(scene, x: np.ndarray, y: np.ndarray, d_w: np.ndarray) -> np.ndarray:
        """(N,) bool: floor points at world (x, y) whose ray towards the light (direction d_w, from
        the light) crosses the table rectangle, i.e. that lie in the table's shadow."""
        s_ = scene.floor_z / d_w[2]  # from z = floor_z up to z = 0 along -d_w (d_w[2] < 0)
        hx = x - s_ * d_w[0] - scene.table_c[0]
        hy = y - s_ * d_w[1] - scene.table_c[1]
        tr = scene.table_R
        return ((np.abs(tr[0, 0] * hx + tr[0, 1] * hy) <= scene.table_half[0])
                & (np.abs(tr[1, 0] * hx + tr[1, 1] * hy) <= scene.table_half[1]))

    def _shadow_maps(self, scene, lights, R_wc, t_wc) -> list:
        """Per light: None, or a :class:`_ShadowMap` for the ``shadow_lights`` strongest lights.
        Objects and distractors cast shadows: each is cast once, alone, in its window of a far
        light camera looking along the light direction."""
        cfg = self.cfg
        out = [None] * len(lights)
        if cfg.shadow_lights <= 0:
            return out
        order = sorted(range(len(lights)), key=lambda i: -lights[i].intensity)[: int(cfg.shadow_lights)]
        S = int(cfg.shadow_map_px)
        D = 5000.0
        centres = np.array([pl.R @ pl.asset.centre + pl.t for pl in scene.placed])
        radii = np.array([pl.asset.radius for pl in scene.placed])
        tgt = centres.mean(0)
        reach = float((np.linalg.norm(centres - tgt, axis=1) + radii).max())
        f = 0.5 * S * (D - reach) / reach
        K_l = np.array([[f, 0.0, 0.5 * S], [0.0, f, 0.5 * S], [0.0, 0.0, 1.0]])
        for i in order:
            d_c = np.asarray(lights[i].direction, dtype=np.float64)
            d_c = d_c / np.linalg.norm(d_c)
            d_w = R_wc.T @ d_c
            if d_w[2] >= -1e-3:  # light from below the table: no shadows modelled
                continue
            R_lw, t_lw = look_at(tgt - D * d_w, tgt, up=(0.0, 0.0, 1.0))
            smap = np.full((S, S), np.inf, dtype=np.float32)
            for pl in scene.placed:
                R = R_lw @ pl.R
                t = R_lw @ pl.t + t_lw
                win = sphere_bbox(R @ pl.asset.centre + t, pl.asset.radius, K_l, S, S)
                if win is None:
                    continue
                dd = self.renderer.render_depth(pl.asset.key, R, t, K_l, S, S, window=win)
                sub = smap[win[1]:win[3], win[0]:win[2]]
                np.minimum(sub, np.where(dd > 0, dd, np.inf), out=sub)
            R_lc = R_lw @ R_wc.T  # camera -> light camera
            out[i] = _ShadowMap(smap=smap, f=f, R_lc=R_lc, t_lc=t_lw - R_lc @ t_wc, to_light=-d_c, d_w=d_w,
                                texel=(D - reach) / f)
        return out

    def _camera_rgb(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Linear radiance (H, W, 3) float32 -> uint8: slight optical blur (0.6 sharp + 0.4 of a
        [1 2 1]^2 / 16 filter), a random white balance and exposure, Gaussian noise."""
        cfg = self.cfg
        p = np.pad(rgb, ((1, 1), (1, 1), (0, 0)), mode="edge")
        h = p[:, 1:-1] * np.float32(2)
        h += p[:, :-2]
        h += p[:, 2:]
        bl = h[1:-1] * np.float32(2)
        bl += h[:-2]
        bl += h[2:]
        gain = (rng.uniform(0.9, 1.1, size=3) * rng.uniform(0.85, 1.15) * 255.0).astype(np.float32)
        out = rgb * np.float32(0.6)
        out += bl * np.float32(0.4 / 16)
        out *= gain
        if cfg.rgb_noise > 0:
            out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(cfg.rgb_noise)
        np.rint(out, out=out)
        np.clip(out, 0, 255, out=out)
        return out.astype(np.uint8)

    def _sensor_depth(self, clean, cosv, owner, scene, rng) -> np.ndarray:
        """Noisy, incomplete uint16 depth. Independent per-pixel dropouts (grazing angle, far side of
        depth jumps, random pixels) are drawn with one uniform field: P(drop) = 1 - prod(1 - p_i)."""
        cfg, W, H = self.cfg, self.W, self.H
        valid = (clean > 0) & (clean <= cfg.max_depth_mm)
        keep = np.ones((H, W), dtype=np.float32)  # prod(1 - p_i)
        if cfg.grazing_cos > 0 and cfg.grazing_dropout > 0:
            keep -= np.clip(1.0 - cosv / np.float32(cfg.grazing_cos), 0.0, 1.0) * np.float32(cfg.grazing_dropout)
        if cfg.edge_dropout > 0:
            z = np.where(valid, clean, 1e9)
            edge = np.zeros((H, W), dtype=bool)
            dx = z[:, 1:] - z[:, :-1]
            jx = np.abs(dx) > cfg.edge_jump_mm
            edge[:, :-1] |= jx & (dx < 0)  # the left pixel is the far one
            edge[:, 1:] |= jx & (dx > 0)
            dy = z[1:] - z[:-1]
            jy = np.abs(dy) > cfg.edge_jump_mm
            edge[:-1] |= jy & (dy < 0)
            edge[1:] |= jy & (dy > 0)
            keep[edge] *= np.float32(1.0 - cfg.edge_dropout)
        if cfg.missing_fraction > 0:
            keep *= np.float32(1.0 - cfg.missing_fraction)
        drop = ~valid | (rng.random((H, W), dtype=np.float32) >= keep)
        # elliptic blobs, every other one centred on an annotated object's pixel
        nb = int(rng.integers(cfg.missing_blobs[0], cfg.missing_blobs[1] + 1))
        gt_codes = np.array([k for k, pl in enumerate(scene.placed) if pl.gt], dtype=np.int8)
        obj_pix = np.flatnonzero(np.isin(owner.ravel(), gt_codes)) if nb else np.zeros(0, dtype=np.int64)
        scale = math.sqrt(W * H / (640.0 * 480.0))
        for i in range(nb):
            if i % 2 == 0 and len(obj_pix):
                cy, cx = divmod(int(obj_pix[int(rng.integers(len(obj_pix)))]), W)
            else:
                cx, cy = int(rng.integers(W)), int(rng.integers(H))
            ra = rng.uniform(*cfg.blob_radius_px) * scale
            rb = ra * rng.uniform(0.4, 1.0)
            th = rng.uniform(0, np.pi)
            m = int(math.ceil(ra)) + 1
            y0, y1, x0, x1 = max(cy - m, 0), min(cy + m + 1, H), max(cx - m, 0), min(cx + m + 1, W)
            yy, xx = np.mgrid[y0:y1, x0:x1]
            u = (xx - cx) * math.cos(th) + (yy - cy) * math.sin(th)
            v = -(xx - cx) * math.sin(th) + (yy - cy) * math.cos(th)
            drop[y0:y1, x0:x1] |= (u / ra) ** 2 + (v / rb) ** 2 <= 1.0
        sigma = cfg.depth_noise_mm + (cfg.depth_noise_per_m / 1000.0) * clean
        q = np.rint((clean + rng.standard_normal((H, W), dtype=np.float32) * sigma) / cfg.depth_scale)
        drop |= (q < 1) | (q > 65535)
        q[drop] = 0
        return q.astype(np.uint16)


# --------------------------------------------------------------------------------------------- output
def _jpg_bytes(img: np.ndarray, quality: int) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


class _Writer:
    """Encodes and writes image files (atomically) on background threads; errors surface in :meth:`wait`."""

    def __init__(self, threads: int = 2, max_pending: int = 64):
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="flose-synth-write")
        self.pending: list = []
        self.max_pending = max_pending

    def _done(self, keep: int) -> None:
        while len(self.pending) > keep:
            self.pending.pop(0).result()

    def png(self, path: Path, img: np.ndarray) -> None:
        self.pending.append(self.pool.submit(lambda: atomic_write_bytes(path, encode_png(img, 1))))
        self._done(self.max_pending)

    def jpg(self, path: Path, img: np.ndarray, quality: int) -> None:
        self.pending.append(self.pool.submit(lambda: atomic_write_bytes(path, _jpg_bytes(img, quality))))
        self._done(self.max_pending)

    def wait(self) -> None:
        self._done(0)

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self.pool.shutdown(wait=True, cancel_futures=True)


# --------------------------------------------------------------------------------------------- models
def _builtin_models(out_models: Path) -> dict[int, ObjectModel]:
    info = {}
    for model, sym in builtin_objects():
        oid = int(model.obj_id)
        save_ply(model, out_models / f"obj_{oid:06d}.ply")
        info[str(oid)] = model_info_to_json(compute_model_info(model, sym))
    write_json(out_models / "models_info.json", info)
    # render what readers will load (float32 PLY vertices)
    return {int(k): load_mesh(out_models / f"obj_{int(k):06d}.ply", int(k)) for k in info}


def _user_models(src: Path, out_models: Path) -> dict[int, ObjectModel]:

    src = Path(src)
    if not src.is_dir():
        raise FloseInputError(src, "models folder not found", "pass a BOP models/ folder with obj_XXXXXX.ply files")
    plys = {}
    for p in sorted(src.iterdir()):
        m = _PLY_NAME.match(p.name)
        if m and p.is_file():
            plys[int(m.group(1))] = p
    if not plys:
        raise FloseInputError(src, "no obj_XXXXXX.ply models in this folder", "BOP names models obj_000001.ply, obj_000002.ply, ...")
    info_path = src / "models_info.json"
    raw: dict[int, dict] = {}
    parsed = {}
    if info_path.is_file():
        data = read_json(info_path, "models_info.json")
        parsed = parse_models_info(data, info_path)
        raw = {int(k): v for k, v in data.items()}
    models, info_out = {}, {}
    for oid, p in plys.items():
        model = load_mesh(p, oid)
        size = float(np.linalg.norm(np.ptp(model.vertices, axis=0)))
        entry = raw.get(oid)
        if entry is None:
            entry = model_info_to_json(compute_model_info(model, Symmetries()))
        diameter = float(entry["diameter"]) if oid not in parsed else parsed[oid].diameter
        if diameter < 5.0 or size < 5.0:
            raise FloseInputError(p, f"model is {size:.4g} units across (diameter {diameter:.4g}): it looks like metres, "
                                     "BOP models are in millimetres",
                                  "scale the mesh (and the models_info.json values) by 1000")
        models[oid] = model
        info_out[str(oid)] = entry
    same = out_models.resolve() == src.resolve() if out_models.exists() else False
    if not same:
        for p in sorted(src.iterdir()):  # meshes and their textures
            if p.is_file() and not p.name.startswith(".") and p.name != "models_info.json":
                atomic_write_bytes(out_models / p.name, p.read_bytes())
    write_json(out_models / "models_info.json", info_out)
    return models


# --------------------------------------------------------------------------------------------- main
def generate_dataset(
    out_dir: str | Path,
    models_dir: str | Path | None = None,
    scenes: int = 2,
    images_per_scene: int = 5,
    seed: int | None = None,
    splits: tuple[str, ...] | list[str] = ("train_pbr", "test"),
    config: SynthConfig | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Write a synthetic BOP dataset to ``out_dir`` and return timing statistics.

    models_dir: a BOP models folder (obj_XXXXXX.ply, optional models_info.json) whose objects are
        used (copied to ``out_dir/models``); None writes the built-in procedural objects.
    scenes: scenes per split; images_per_scene: views of each scene.
    seed: overrides ``config.seed`` when given. Same seed and config => identical files.
    splits: split folders to write; ``train*`` splits store JPEG RGB, the others PNG.
        ``test_targets_bop19.json`` lists the instances of split ``test`` with
        ``visib_fract >= config.min_visib_fract``.
    overwrite: a split folder that exists and is not empty is an error (old scenes would mix
        with the new ones); with overwrite=True it is deleted first.

    Returns ``{"out_dir", "images", "seconds", "images_per_second", "setup_seconds",
    "splits": {split: {"scenes", "images", "instances", "seconds", "images_per_second"}}}``
    (``seconds`` wall clock; ``setup_seconds``: writing the models and building the renderer).
    Raises FloseInputError for a bad models folder (missing, no meshes, meshes in metres) or a
    bad config.
    """
    cfg = dataclasses.replace(config) if config is not None else SynthConfig()
    if seed is not None:
        cfg.seed = int(seed)
    cfg.validate()
    if int(scenes) < 1 or int(images_per_scene) < 1:
        raise FloseInputError(None, f"scenes = {scenes}, images_per_scene = {images_per_scene}", "both must be >= 1",
                              field="generate_dataset")
    splits = list(splits)
    if not splits or len(set(splits)) != len(splits) or any(not s or "/" in s or s.startswith("models") for s in splits):
        raise FloseInputError(None, f"bad split names {splits}", "e.g. ('train_pbr', 'test')", field="splits")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FloseInputError(out, "output path is a file", "pass a folder for the dataset")
    for split in splits:
        sd = out / split
        if sd.exists() and (not sd.is_dir() or any(sd.iterdir())):
            if not overwrite:
                raise FloseInputError(sd, "split folder exists and is not empty",
                                      "choose a new output folder, delete it, or pass overwrite=True (--overwrite)")
            if sd.is_dir():
                import shutil

                shutil.rmtree(sd)
            else:
                sd.unlink()
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    out_models = out / "models"
    models = _builtin_models(out_models) if models_dir is None else _user_models(Path(models_dir), out_models)
    K = cfg.intrinsics()
    cam = Camera(K=K, width=int(cfg.width), height=int(cfg.height), depth_scale=float(cfg.depth_scale))
    write_json(out / "camera.json", {"cx": cam.cx, "cy": cam.cy, "depth_scale": cam.depth_scale, "fx": cam.fx,
                                     "fy": cam.fy, "height": cam.height, "width": cam.width})
    cfg_json = dataclasses.asdict(cfg)
    cfg_json["K"] = K.tolist()
    write_json(out / "synth_config.json", {"generator": "flose.synth", "config": cfg_json,
                                           "models": "builtin" if models_dir is None else str(models_dir),
                                           "scenes": int(scenes), "images_per_scene": int(images_per_scene),
                                           "splits": splits})
    renderer = Renderer(models)
    assets = [_Asset.of(oid, oid, m) for oid, m in sorted(models.items())]
    maker = _ImageMaker(cfg, renderer)
    setup_seconds = time.perf_counter() - t_start

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(splits) * int(scenes) * int(images_per_scene), unit="img", desc="synth", leave=False)
    stats = {"out_dir": str(out), "setup_seconds": setup_seconds, "splits": {}}
    targets = []
    writer = _Writer()
    try:
        for split in splits:
            t0 = time.perf_counter()
            sk = _split_key(split)
            ext = "jpg" if split.startswith("train") else "png"
            n_inst = 0
            for scene_id in range(int(scenes)):
                scene = _make_scene(_rng(cfg.seed, sk, scene_id, 0), cfg, assets, renderer)
                sd = out / split / f"{scene_id:06d}"
                cams, gts_all, infos_all = {}, {}, {}
                for im_id in range(int(images_per_scene)):
                    rng = _rng(cfg.seed, sk, scene_id, 1, im_id)
                    rgb, depth, cam_e, gts, infos, masks = maker.make(scene, rng)
                    name = f"{im_id:06d}"
                    if ext == "jpg":
                        writer.jpg(sd / "rgb" / f"{name}.jpg", rgb, cfg.jpg_quality)
                    else:
                        writer.png(sd / "rgb" / f"{name}.png", rgb)
                    writer.png(sd / "depth" / f"{name}.png", depth)
                    for gi, (m, mv) in enumerate(masks):
                        writer.png(sd / "mask" / f"{name}_{gi:06d}.png", m)
                        writer.png(sd / "mask_visib" / f"{name}_{gi:06d}.png", mv)
                    cams[str(im_id)] = cam_e
                    gts_all[str(im_id)] = gts
                    infos_all[str(im_id)] = infos
                    n_inst += len(gts)
                    if split == "test":
                        cnt: dict[int, int] = {}
                        for g, inf in zip(gts, infos):
                            if inf["visib_fract"] >= cfg.min_visib_fract:
                                cnt[g["obj_id"]] = cnt.get(g["obj_id"], 0) + 1
                        targets += [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id}
                                    for o, c in sorted(cnt.items())]
                    if bar is not None:
                        bar.set_description(f"synth {split}")
                        bar.update(1)
                writer.wait()  # the scene's images are on disk before its annotations
                write_json(sd / "scene_camera.json", cams)
                write_json(sd / "scene_gt.json", gts_all)
                write_json(sd / "scene_gt_info.json", infos_all)
            dt = time.perf_counter() - t0
            n_im = int(scenes) * int(images_per_scene)
            stats["splits"][split] = {"scenes": int(scenes), "images": n_im, "instances": n_inst, "seconds": dt,
                                      "images_per_second": n_im / dt if dt > 0 else float("inf")}
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    if "test" in splits:
        write_json(out / "test_targets_bop19.json", targets)
    total = sum(s["images"] for s in stats["splits"].values())
    secs = time.perf_counter() - t_start
    stats.update(images=total, seconds=secs, images_per_second=total / secs if secs > 0 else float("inf"))
    return stats
