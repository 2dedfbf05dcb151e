"""Scene layout: where everything in a synthetic scene is, from the resting objects to the viewing cameras.

A scene is one arrangement, many views (as in BOP). The objects rest on a textured table (a finite rectangle
above a floor): each gets a random rotation, biased to stable poses (a bounding-box face down), and is lowered
until its lowest vertex touches the table; the objects are packed into a cluster about ``cluster_width_mm`` wide
(footprints on a grid of ``_CELL_MM`` cells do not overlap, gaps of 0..``max_gap_mm``), so they occlude each
other. Primitive distractors (boxes, cylinders, spheres, capsules, cones with random vertex colours) stand among
them: rendered, occluding and casting shadows, but not annotated. Every image moves the camera (random azimuth,
elevation, distance and a little roll, ``look_at`` the cluster; every annotated centre in front of the camera,
most inside the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flose.geometry.render import Renderer
from flose.geometry.rigid import axis_angle_to_R, look_at, random_rotation
from flose.synth.config import SynthConfig
from flose.synth.textures import PlaneTexture, hsv_to_rgb
from flose.types import ObjectModel

__all__ = ["Asset", "Placed", "Scene", "make_scene", "rotation_z", "sample_camera"]

#: Renderer keys of the distractor meshes (object ids are small positive integers).
_DISTRACTOR_KEY0 = 1_000_000


def rotation_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about z, with ``cos a`` on the diagonal.

    Not :func:`flose.geometry.rigid.axis_angle_to_R`: Rodrigues gives ``1 - (1 - cos a)`` there, which differs
    from ``cos a`` in the last bit for many angles, and the scenes are defined by these exact numbers.
    """
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Asset:
    """A renderable mesh: renderer key, the model, its bounding sphere (model frame)."""

    key: int
    obj_id: int  # 0 for distractors
    model: ObjectModel
    centre: np.ndarray
    radius: float
    verts: np.ndarray  # vertices used for placement (all of them, or a subsample)
    gloss: float = 0.0  # in [0, 1): strength/sharpness of the highlight, fixed per asset

    @classmethod
    def of(cls, key: int, obj_id: int, model: ObjectModel, max_verts: int = 20000) -> "Asset":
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
    import trimesh  # heavy: imported when a scene first needs a distractor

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
    c1 = hsv_to_rgb(rng.random(), rng.uniform(0.2, 0.9), rng.uniform(0.3, 0.95))
    c2 = hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.9), rng.uniform(0.2, 0.95))
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    proj = (V - V.mean(0)) @ d
    freq = rng.uniform(0.0, 0.08)
    w = (np.sin(proj * freq * 2 * np.pi) > 0) if freq > 0.02 else (proj > 0)
    col = np.where(w[:, None], c1, c2) * 255.0 + rng.normal(0, 8, size=(len(V), 3))
    colors = np.clip(np.round(col), 0, 255).astype(np.uint8)
    return ObjectModel(obj_id=key, vertices=V, faces=F, vertex_colors=colors)


@dataclass
class Placed:
    """One asset of a scene at its resting pose; ``gt``: annotated (objects) or not (distractors)."""

    asset: Asset
    R: np.ndarray  # model -> world
    t: np.ndarray  # mm
    gt: bool


@dataclass
class Scene:
    """A scene's arrangement, fixed over all its views: placed assets, table, floor, background."""

    placed: list
    table_tex: PlaneTexture
    floor_tex: PlaneTexture
    table_R: np.ndarray  # world xy -> table-rectangle frame (2x2)
    table_c: np.ndarray  # (2,) centre of the table rectangle
    table_half: np.ndarray  # (2,) half extents
    floor_z: float
    bg: tuple  # background colours (top, bottom) and noise level
    target: np.ndarray  # (3,) world point the cameras look at


def _rest_rotation(rng: np.random.Generator, p_stable: float) -> np.ndarray:
    """Model -> world rotation: with probability ``p_stable`` a bounding-box face down (small tilt, random yaw),
    otherwise uniformly random."""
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
    return rotation_z(rng.uniform(0, 2 * np.pi)) @ tilt @ R0


#: Cell size of the footprint / occupancy grid (mm): the resolution at which footprints may not overlap.
_CELL_MM = 5.0


def _unit2(a: float) -> np.ndarray:
    return np.array([math.cos(a), math.sin(a)])


def _footprint(xy: np.ndarray):
    """Footprint of points (N, 2) mm around the origin on a grid of _CELL_MM cells: the convex hull,
    grown by about one cell. Returns (lower cell index (2,), (a, b) bool mask)."""
    from scipy.spatial import ConvexHull, QhullError  # heavy: imported on first use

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


def make_scene(rng: np.random.Generator, cfg: SynthConfig, assets: list[Asset], renderer: Renderer) -> Scene:
    """Draw one arrangement: the objects and distractors (the distractor meshes are added to ``renderer``),
    their packed resting poses, the table rectangle and floor under the cluster, their textures, the background."""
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
        chosen.append((Asset.of(key, 0, m), False))

    placed: list[Placed] = []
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
        placed.append(Placed(asset, R, t, is_gt))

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
    top = hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.4), rng.uniform(0.3, 0.9))
    bottom = hsv_to_rgb(rng.random(), rng.uniform(0.0, 0.4), rng.uniform(0.2, 0.8))
    return Scene(placed=placed, table_tex=PlaneTexture(rng, 2560.0, 1024),
                  floor_tex=PlaneTexture(rng, 3072.0, 512, dark=True), table_R=Rt,
                  table_c=centre, table_half=half, floor_z=-rng.uniform(650.0, 800.0),
                  bg=(top, bottom, rng.uniform(0.01, 0.05)), target=target)


def sample_camera(rng: np.random.Generator, cfg: SynthConfig, scene: Scene, K: np.ndarray):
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
        R = rotation_z(math.radians(rng.uniform(-cfg.roll_deg, cfg.roll_deg))) @ R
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
