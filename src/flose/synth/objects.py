"""The catalogue of built-in procedural objects (millimetres), each with its BOP symmetry annotation.

The set is small but covers the cases a 6D pose method must handle (see :data:`BUILTIN_NAMES`):

== =========== ============================================================================
id name        what it covers
== =========== ============================================================================
1  drill       textured, asymmetric: six merged boxes (head, chuck, handle, trigger, battery
               base) with a multi-colour pattern that differs on every side
2  can         rotationally symmetric SHAPE with an asymmetric texture (hue-wheel label, a
               white stripe, a black logo, a tab on the lid); NO symmetry annotated
3  box         discrete symmetry: 80 x 60 x 120 box, 180 deg about x, y and z; its colours
               (face colour x octant checker ``sign(x*y*z)`` x bands in ``|z|``) are invariant
               under exactly those rotations
4  bowl        continuous symmetry about z through the origin; colours are rings only
5  mug         thin, often hidden part: a rotationally coloured mug body plus a 10 mm thick
               handle, so with the handle hidden the pose is ambiguous; not symmetric
6  bracket     texture-less L-bracket with unequal arms and off-centre holes; asymmetric shape
7  bunny       smooth organic blob (ears, nose, tail) with soft colour patches and spots
8  label_can   hard case, opt-in: a plain off-white cylinder whose ONLY asymmetry is a printed
               label over 80 deg of its side (red, white text bars, a black block), so from
               most views the rotation about its axis is ambiguous; NO symmetry annotated
== =========== ============================================================================

:data:`DEFAULT_IDS` (1-7) are what ``flose synth`` writes unless told otherwise and what the packaged
checkpoint was trained on; :data:`HARD_IDS` are catalogue objects of the kinds an independent dataset found
hardest (the label-only cylinder; the handle-only mug is id 5), written with ``flose synth --builtin all``.

Every mesh is closed (the mug is two closed shells: body and handle, whose ends are buried in
the body wall), has per-vertex RGB colours (uint8) and unit vertex normals (area-weighted face
normals, outward), and its origin at the centre of its bounding box (BOP).  Faces are small
(about ``_H`` = 4 mm edges) so vertex colours can carry the patterns.  Everything is
deterministic: no global random state is used or changed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from flose.geometry.rigid import axis_angle_to_R, make_T
from flose.synth.meshgen import arc, finish, icosphere, in_box, orient_outward, revolve, tube, voxel_surface
from flose.synth.textures import hsv_to_rgb
from flose.types import ObjectModel, Symmetries

__all__ = ["BUILTIN_NAMES", "DEFAULT_IDS", "HARD_IDS", "builtin_objects", "resolve_builtin_ids"]

#: Target edge length of the procedural meshes, mm.
_H = 4.0

#: obj_id -> short name of the built-in objects.
BUILTIN_NAMES: dict[int, str] = {
    1: "drill",
    2: "can",
    3: "box",
    4: "bowl",
    5: "mug",
    6: "bracket",
    7: "bunny",
    8: "label_can",
}

#: The built-in objects ``flose synth`` writes by default (the packaged checkpoint's objects).
DEFAULT_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7)
#: Opt-in catalogue objects of the hard kinds (``builtin_objects("all")``, ``flose synth --builtin all``).
HARD_IDS: tuple[int, ...] = (8,)

def _drill() -> ObjectModel:
    """1: drill-like block (x forward, z up), 172 x 64 x 132 mm, asymmetric, multi-colour."""
    head = (0, 136, -24, 24, 88, 132)
    rear = (-8, 0, -16, 16, 96, 124)
    chuck = (136, 164, -12, 12, 100, 120)
    handle = (40, 76, -16, 16, 28, 88)
    trigger = (76, 84, -8, 8, 64, 80)
    base = (16, 100, -32, 32, 0, 28)
    V, F = voxel_surface([head, rear, chuck, handle, trigger, base], _H)
    x, y, z = V[:, 0], V[:, 1], V[:, 2]
    col = np.zeros((len(V), 3))
    assigned = np.zeros(len(V), dtype=bool)

    def paint(mask, rgb):
        m = mask & ~assigned
        col[m] = rgb
        assigned[m] = True

    e = 1e-6
    # Chuck: silver with two black rings.
    inc = in_box(V, chuck) & (x > chuck[0] + e)
    ring = ((x >= 144 - e) & (x <= 148 + e)) | ((x >= 156 - e) & (x <= 160 + e))
    paint(inc & ring, (25, 25, 25))
    paint(inc, (185, 185, 195))
    paint(in_box(V, trigger) & (x > trigger[0] + e), (255, 140, 0))
    paint(in_box(V, rear) & (x < rear[1] - e), (30, 30, 30))
    # Head: red with a back-to-front gradient, a yellow logo with black bars on the left (+y)
    # side, a blue-and-white checker on the right (-y) side, vent slots on top.
    inh = in_box(V, head)
    logo = (x >= 20 - e) & (x <= 88 + e) & (z >= 100 - e) & (z <= 124 + e)
    bars = (((x >= 28 - e) & (x <= 36 + e)) | ((x >= 48 - e) & (x <= 52 + e))
            | ((x >= 68 - e) & (x <= 80 + e) & (z >= 112 - e)))
    paint(inh & (y > head[3] - e) & logo & bars, (20, 20, 20))
    paint(inh & (y > head[3] - e) & logo, (250, 210, 30))
    checker = ((np.floor((x + e) / 8) + np.floor((z + e) / 8)) % 2) == 0
    paint(inh & (y < head[2] + e) & logo & checker, (20, 60, 200))
    paint(inh & (y < head[2] + e) & logo, (240, 240, 240))
    vents = (x >= 84 - e) & (x <= 128 + e) & ((np.floor((x + e) / 8) % 2) == 0)
    paint(inh & (z > head[5] - e) & vents, (15, 15, 15))
    paint(inh & (z < head[4] + e), (120, 20, 20))
    grad = np.clip(x / head[1], 0, 1)
    hc = np.stack([150 + 90 * grad, 25 + 30 * (1 - grad), np.full_like(grad, 30.0)], axis=1)
    m = inh & ~assigned
    col[m] = hc[m]
    assigned |= m
    # Handle: black with grip rings on its sides, grey-green on the left, tan on the right.
    inhd = in_box(V, handle)
    grip = (z >= 36 - e) & (z <= 80 + e) & ((np.floor((z + e) / 8) % 2) == 1)
    paint(inhd & grip & (y > handle[3] - e), (90, 125, 90))
    paint(inhd & grip & (y < handle[2] + e), (170, 130, 80))
    paint(inhd, (35, 35, 38))
    # Battery base: dark grey; green LEDs in front, an orange label at the back, a white strip on
    # the left, a blue strip on the right, light grey bottom.
    inb = in_box(V, base)
    leds = (np.abs(y) <= 20 + e) & (z >= 12 - e) & (z <= 20 + e) & ((np.floor((y + 100 + e) / 8) % 2) == 0)
    paint(inb & (x > base[1] - e) & leds, (40, 220, 60))
    paint(inb & (x < base[0] + e) & (z >= 8 - e) & (z <= 20 + e), (255, 120, 20))
    paint(inb & (y > base[3] - e) & (z >= 8 - e) & (z <= 20 + e) & (x >= 32 - e), (235, 235, 235))
    paint(inb & (y < base[2] + e) & (z >= 8 - e) & (z <= 20 + e) & (x <= 80 + e), (40, 90, 220))
    paint(inb & (z < e), (150, 150, 155))
    paint(inb, (60, 60, 70))
    paint(np.ones(len(V), dtype=bool), (128, 128, 128))  # nothing should be left, but be safe
    return finish(1, V, F, col)


def _can() -> ObjectModel:
    """2: can, radius 33 mm, height 120 mm, bevelled rims; asymmetric label and lid mark."""
    R, H2, b = 33.0, 60.0, 3.0
    pieces = [
        [(0.0, -H2), (R - b, -H2)],  # 0 bottom
        [(R - b, -H2), (R, -H2 + b)],  # 1 lower bevel
        [(R, -H2 + b), (R, H2 - b)],  # 2 wall
        [(R, H2 - b), (R - b, H2)],  # 3 upper bevel
        [(R - b, H2), (0.0, H2)],  # 4 lid
    ]
    V, F, r, z, phi, piece = revolve(pieces, _H)
    F = orient_outward(V, F)
    col = np.tile([190.0, 190.0, 196.0], (len(V), 1))  # silver
    e = 1e-6
    label = (piece == 2) & (np.abs(z) <= 45 + e)
    deg = np.degrees(phi)
    col[label] = hsv_to_rgb(0.08 + 0.75 * phi[label] / (2 * np.pi), 0.8, 0.85) * 255.0
    stripe = label & ((deg <= 15 + e) | (deg >= 345 - e))
    col[stripe] = (245, 245, 245)
    logo = label & (deg >= 60 - e) & (deg <= 120 + e) & (np.abs(z) <= 16 + e)
    col[logo] = (20, 20, 20)
    dot = logo & (np.abs(z) <= 6 + e) & (np.abs(deg - 90) <= 12 + e)
    col[dot] = (250, 220, 0)
    tab = (piece == 4) & ((V[:, 0] - 15) ** 2 + V[:, 1] ** 2 <= 8.5 ** 2)
    col[tab] = (60, 60, 60)
    col[piece == 0] = (165, 165, 170)
    return finish(2, V, F, col)


def _box() -> ObjectModel:
    """3: box 80 x 60 x 120 mm; colours invariant under 180 deg about x, y, z (and nothing else)."""
    hx, hy, hz = 40.0, 30.0, 60.0
    V, F = voxel_surface([(-hx, hx, -hy, hy, -hz, hz)], _H)
    x, y, z = V[:, 0], V[:, 1], V[:, 2]
    e = 1e-6
    ax, ay, az = np.abs(x) > hx - e, np.abs(y) > hy - e, np.abs(z) > hz - e
    col = np.zeros((len(V), 3))
    # Face colour by which face a vertex lies on (edges: z faces win, then x): depends only on
    # |x|, |y|, |z|, so it is invariant under every sign flip.
    col[ay] = (60, 110, 200)
    col[ax] = (220, 180, 40)
    col[az] = (200, 60, 60)
    # Octant checker sign(x*y*z): each 180 deg rotation about a coordinate axis flips two signs,
    # so it keeps the product; a 90 deg rotation or a mirror would not.
    s = np.sign(x) * np.sign(y) * np.sign(z)
    col[s > 0] *= 0.55
    col[s == 0] = (235, 235, 235)  # the planes x=0, y=0, z=0 are white lines
    # Bands at |z| in [40, 48] on the side faces (invariant under all sign flips).
    band = (~az) & (np.abs(z) >= 40 - e) & (np.abs(z) <= 48 + e)
    col[band] = (30, 30, 30)
    return finish(3, V, F, col)


def _bowl() -> ObjectModel:
    """4: bowl, rim radius 70 mm, height 60 mm, wall 5 mm; colours are rings (continuous symmetry)."""
    zb, zt = -30.0, 30.0
    rr = 2.5  # rim radius
    pieces = [
        [(0.0, zb), (30.0, zb)],  # 0 outer bottom (foot)
        arc((30.0, zt - rr), (40.0, zt - rr - zb), -np.pi / 2, 0.0),  # 1 outer wall
        arc((67.5, zt - rr), (rr, rr), 0.0, np.pi / 2),  # 2 rounded rim, outer half (apex exact)
        arc((67.5, zt - rr), (rr, rr), np.pi / 2, np.pi),  # 3 rounded rim, inner half
        arc((30.0, zt - rr), (35.0, zt - rr - (zb + 5.0)), 0.0, -np.pi / 2),  # 4 inner wall
        [(30.0, zb + 5.0), (0.0, zb + 5.0)],  # 5 inner bottom
    ]
    V, F, r, z, phi, piece = revolve(pieces, _H)
    F = orient_outward(V, F)
    e = 1e-6
    col = np.tile([238.0, 236.0, 228.0], (len(V), 1))  # outer: off-white
    col[(piece == 1) & (z >= 14 - e)] = (40, 70, 160)  # blue band below the rim
    col[(piece == 1) & (z >= 18 - e) & (z <= 20 + e)] = (238, 236, 228)  # thin white line in it
    col[(piece == 2) | (piece == 3)] = (40, 70, 160)  # blue rim
    col[piece == 4] = (245, 228, 190)  # inside: cream
    col[(piece == 4) & (z >= 10 - e) & (z <= 14 + e)] = (200, 50, 40)  # red ring inside
    col[piece == 5] = (245, 228, 190)
    col[(piece == 5) & (r >= 14 - e) & (r <= 20 + e)] = (200, 50, 40)  # red ring on the bottom
    col[piece == 0] = (170, 160, 150)  # unglazed foot
    return finish(4, V, F, col)


def _mug() -> ObjectModel:
    """5: mug, body radius 40 mm, height 96 mm, wall 5 mm, plus a 10 x 14 mm handle (x side)."""
    R, Ri, zb, zt, bot = 40.0, 35.0, -48.0, 48.0, 6.0
    pieces = [
        [(0.0, zb), (R - 2.0, zb)],  # 0 bottom
        [(R - 2.0, zb), (R, zb + 2.0)],  # 1 bevel
        [(R, zb + 2.0), (R, zt)],  # 2 outer wall
        [(R, zt), (Ri, zt)],  # 3 rim
        [(Ri, zt), (Ri, zb + bot)],  # 4 inner wall
        [(Ri, zb + bot), (0.0, zb + bot)],  # 5 inner bottom
    ]
    Vb, Fb, r, z, phi, piece = revolve(pieces, _H)
    Fb = orient_outward(Vb, Fb)
    e = 1e-6
    teal = np.array([30.0, 140.0, 150.0])
    cb = np.tile(teal, (len(Vb), 1))
    cb[(piece == 2) & (z >= 26 - e) & (z <= 34 + e)] = (245, 245, 245)  # white band (a ring)
    cb[(piece == 3) | (piece == 4) | (piece == 5)] = (242, 242, 238)  # white inside and rim
    cb[(piece == 0) | (piece == 1)] = (120, 120, 120)  # unglazed bottom
    # Handle: centre line an elliptic arc from (37.5, 0, 30) out to (67.5, 0, 0) and back to
    # (37.5, 0, -30); it starts and ends inside the 5 mm wall (r in [35, 40]) so the two closed
    # shells overlap only there.  Cross-section half-axes 5 mm (in the xz plane) and 7 mm (y).
    ax_, az_, x0 = 30.0, 30.0, 37.5
    n_path = int(math.ceil(math.pi * 0.5 * (ax_ + az_) / 3.0)) + 1
    a = np.linspace(0.0, np.pi, n_path)
    path = np.stack([x0 + ax_ * np.sin(a), np.zeros_like(a), az_ * np.cos(a)], axis=1)
    Vh, Fh = tube(path, np.array([0.0, 1.0, 0.0]), 5.0, 7.0, 12)
    Fh = orient_outward(Vh, Fh)
    ch = np.tile(teal, (len(Vh), 1))
    V = np.concatenate([Vb, Vh])
    F = np.concatenate([Fb, Fh + len(Vb)])
    return finish(5, V, F, np.concatenate([cb, ch]))


def _bracket() -> ObjectModel:
    """6: L-bracket, 120 x 60 x 80 mm, 8 mm plates, unequal arms, three off-centre holes; grey."""
    horiz = (0, 120, 0, 60, 0, 8)
    vert = (0, 8, 0, 60, 8, 80)
    holes = [(40, 52, 24, 36, 0, 8), (88, 100, 16, 28, 0, 8), (0, 8, 12, 24, 48, 60)]
    V, F = voxel_surface([horiz, vert], _H, holes)
    col = np.tile([158.0, 163.0, 170.0], (len(V), 1))  # zinc grey, texture-less
    return finish(6, V, F, col)


def _bunny() -> ObjectModel:
    """7: bunny-like blob (x forward, z up) from a deformed icosphere; soft patches and spots."""
    d, F = icosphere(4)  # 2562 unit directions
    axes = np.array([42.0, 31.0, 32.0])
    rad = 1.0 / np.sqrt(((d / axes) ** 2).sum(axis=1))

    def bump(c, amp, width):
        c = np.asarray(c, float) / np.linalg.norm(c)
        return amp * np.exp(-(1.0 - d @ c) / width)

    rad = (rad
           + bump((-0.25, 0.40, 1.0), 34.0, 0.015)  # left ear (longer)
           + bump((-0.45, -0.35, 1.0), 28.0, 0.016)  # right ear (shorter, tilted back)
           + bump((1.0, 0.0, 0.35), 8.0, 0.05)  # nose / head
           + bump((-1.0, 0.0, -0.1), 9.0, 0.02)  # tail
           + bump((0.5, 0.45, -1.0), 5.0, 0.04)  # front-left foot
           + bump((0.5, -0.45, -1.0), 5.0, 0.04)  # front-right foot
           + bump((-0.4, 0.0, -1.0), 4.0, 0.08))  # hind
    V = d * rad[:, None]
    F = orient_outward(V, F)
    # Colours: warm brown with a gradient, cream belly, pink inner ears and nose, dark spots on
    # the back (fixed seed, local generator).
    col = np.stack([150 + 40 * d[:, 0], 100 + 25 * d[:, 2], 60 + 20 * d[:, 1]], axis=1)
    belly = (d[:, 2] < -0.35) & (d[:, 0] > -0.2)
    col[belly] = (235, 220, 190)
    ears = rad > 1.0 / np.sqrt(((d / axes) ** 2).sum(axis=1)) + 6.0
    ears &= d[:, 2] > 0.6
    col[ears & (d[:, 0] > -0.3)] = (235, 150, 170)
    nose = d @ (np.array([1.0, 0.0, 0.35]) / np.linalg.norm([1.0, 0.0, 0.35])) > 0.985
    col[nose] = (60, 30, 30)
    rng = np.random.default_rng(7)
    centres = rng.normal(size=(6, 3)) * np.array([0.5, 0.5, 0.2]) + np.array([-0.6, 0.35, 0.5])
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    for c in centres:
        col[(d @ c > 0.97) & ~ears] = (70, 45, 30)
    return finish(7, V, F, col)


def _label_can() -> ObjectModel:
    """8: plain cylinder, radius 35 mm, height 110 mm, bevelled rims; a label over 80 deg of the side only."""
    R, H2, b = 35.0, 55.0, 3.0
    pieces = [
        [(0.0, -H2), (R - b, -H2)],  # 0 bottom
        [(R - b, -H2), (R, -H2 + b)],  # 1 lower bevel
        [(R, -H2 + b), (R, H2 - b)],  # 2 wall
        [(R, H2 - b), (R - b, H2)],  # 3 upper bevel
        [(R - b, H2), (0.0, H2)],  # 4 lid
    ]
    V, F, _r, z, phi, piece = revolve(pieces, _H)
    F = orient_outward(V, F)
    col = np.tile([226.0, 224.0, 216.0], (len(V), 1))  # off-white body: no cue about the axis
    col[(piece == 0) | (piece == 4)] = (150, 150, 155)  # grey lid and bottom (rotationally uniform)
    e = 1e-6
    deg = np.degrees(phi)
    label = (piece == 2) & (deg <= 80 + e) & (np.abs(z) <= 32 + e)
    col[label] = (180, 30, 40)  # red label
    # White "text" bars of different lengths on three rows, then a black block (a barcode's place).
    for z0, z1, d0, d1 in ((18, 26, 8, 72), (4, 10, 8, 52), (-10, -4, 20, 72)):
        col[label & (z >= z0 - e) & (z <= z1 + e) & (deg >= d0 - e) & (deg <= d1 + e)] = (245, 245, 245)
    col[label & (z >= -28 - e) & (z <= -18 + e) & (deg >= 44 - e) & (deg <= 76 + e)] = (20, 20, 20)
    return finish(8, V, F, col)


_BUILDERS = {1: _drill, 2: _can, 3: _box, 4: _bowl, 5: _mug, 6: _bracket, 7: _bunny, 8: _label_can}


def _rot(axis: int, angle: float) -> np.ndarray:
    """4x4 rotation about coordinate axis ``axis`` through the origin, rounded to 12 decimals so the exact
    angles used here (multiples of pi) give exact 0 / +-1 entries in models_info.json."""
    T = make_T(axis_angle_to_R(np.eye(3)[axis], angle), np.zeros(3))
    return np.round(T, 12) + 0.0  # + 0.0: no negative zeros


def _symmetries(obj_id: int) -> Symmetries:
    if obj_id == 3:
        return Symmetries(discrete=np.stack([_rot(0, np.pi), _rot(1, np.pi), _rot(2, np.pi)]))
    if obj_id == 4:
        return Symmetries(continuous=((np.array([0.0, 0.0, 1.0]), np.zeros(3)),))
    return Symmetries()


@functools.cache
def _cached(obj_id: int) -> tuple:
    return _BUILDERS[obj_id](), _symmetries(obj_id)


def resolve_builtin_ids(ids: Sequence[int] | str | None = None) -> tuple[int, ...]:
    """Catalogue ids from a selection: None or ``"default"`` -> :data:`DEFAULT_IDS`, ``"all"`` -> every id, a
    comma-separated string (``"1,5,8"``) or a sequence of ints -> those ids, sorted and unique.

    Raises ValueError for an id that is not in the catalogue (the message names the known ids)."""
    if ids is None or (isinstance(ids, str) and ids.strip() == "default"):
        return DEFAULT_IDS
    if isinstance(ids, str) and ids.strip() == "all":
        return tuple(sorted(_BUILDERS))
    if isinstance(ids, str):
        try:
            ids = [int(x) for x in ids.split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"built-in object selection {ids!r}: use 'default', 'all' or ids like '1,5,8'") from None
    out = tuple(sorted({int(i) for i in ids}))
    bad = [i for i in out if i not in _BUILDERS]
    if bad or not out:
        known = ", ".join(f"{i} {n}" for i, n in BUILTIN_NAMES.items())
        raise ValueError(f"built-in object ids {bad or 'none'} are not in the catalogue ({known})")
    return out


def builtin_objects(ids: Sequence[int] | str | None = None) -> list[tuple[ObjectModel, Symmetries]]:
    """The built-in procedural objects with their BOP symmetry annotations.

    ids: which objects (:func:`resolve_builtin_ids`); None gives :data:`DEFAULT_IDS` (1-7), ``"all"`` the
    whole catalogue including :data:`HARD_IDS`.
    Returns a new list of ``(ObjectModel, Symmetries)`` in id order; models are in mm with their origin at
    the centre of their bounding box, per-vertex colours (V, 3) uint8 and unit normals (V, 3).
    The meshes are built once and cached; every call returns fresh, writeable copies, so
    callers cannot change what later callers get.
    """
    out = []
    for i in resolve_builtin_ids(ids):
        m, s = _cached(i)
        mc = ObjectModel(
            obj_id=m.obj_id,
            vertices=m.vertices.copy(),
            faces=m.faces.copy(),
            vertex_normals=m.vertex_normals.copy(),
            vertex_colors=m.vertex_colors.copy(),
        )
        sc = Symmetries(discrete=s.discrete.copy(),
                        continuous=tuple((np.array(a, dtype=np.float64), np.array(o, dtype=np.float64))
                                         for a, o in s.continuous))
        out.append((mc, sc))
    return out
