"""Mesh-generation primitives for the procedural objects (all lengths in mm).

Each builder returns plain arrays: vertices (V, 3) float64 and faces (F, 3) int64. The shells are closed and
every triangle of a shell is wound the same way by construction, so :func:`orient_outward` only has to fix the
global sign; :func:`finish` turns the arrays into a frozen :class:`~flose.types.ObjectModel` (origin at the
bounding-box centre, as BOP places it, with area-weighted unit vertex normals).
"""

from __future__ import annotations

import math

import numpy as np

from flose.types import ObjectModel

__all__ = ["arc", "finish", "icosphere", "in_box", "orient_outward", "revolve", "tube", "voxel_surface"]


def voxel_surface(boxes, h: float, holes=()) -> tuple[np.ndarray, np.ndarray]:
    """Boundary surface of a union of axis-aligned boxes minus ``holes``, on a lattice of pitch ``h``.

    boxes, holes: sequences of ``(x0, x1, y0, y1, z0, z1)`` in mm, all multiples of ``h``.
    Returns vertices (V, 3) float64 mm (lattice points, shared -> closed mesh) and faces (F, 3)
    int64, wound counter-clockwise seen from outside.  The caller must avoid boxes that touch
    only along an edge or at a corner (that would give a non-manifold surface).
    """
    allb = np.asarray(list(boxes) + list(holes), dtype=np.float64)
    lo = allb[:, 0::2].min(axis=0)
    hi = allb[:, 1::2].max(axis=0)
    n = np.round((hi - lo) / h).astype(int)
    occ = np.zeros(tuple(n + 2), dtype=bool)  # one empty cell of padding on each side

    def cells(b):
        b = np.asarray(b, dtype=np.float64)
        i0 = np.round((b[0::2] - lo) / h).astype(int) + 1
        i1 = np.round((b[1::2] - lo) / h).astype(int) + 1
        return tuple(slice(a, c) for a, c in zip(i0, i1))

    for b in boxes:
        occ[cells(b)] = True
    for b in holes:
        occ[cells(b)] = False

    shape_pts = np.array(occ.shape) + 1  # lattice points per axis
    quads = []
    # Unit offsets of the 4 corners of a face orthogonal to `ax`, ordered CCW seen from +ax.
    for ax in range(3):
        a1, a2 = (ax + 1) % 3, (ax + 2) % 3  # (a1 x a2) = +ax
        d = occ.astype(np.int8)
        diff = np.diff(d, axis=ax)  # -1: inside -> outside (normal +ax); +1: outside -> inside
        for sign in (-1, 1):
            idx = np.argwhere(diff == sign)  # cell index c (lower cell), face at lattice c+1 along ax
            if len(idx) == 0:
                continue
            base = idx.copy()
            base[:, ax] += 1
            corners = []
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = base.copy()
                p[:, a1] += du
                p[:, a2] += dv
                corners.append(np.ravel_multi_index(p.T, shape_pts))
            q = np.stack(corners, axis=1)
            if sign == 1:  # normal points to -ax: reverse the winding
                q = q[:, ::-1]
            quads.append(q)
    quads = np.concatenate(quads, axis=0)
    used, inv = np.unique(quads.ravel(), return_inverse=True)
    quads = inv.reshape(-1, 4)
    ijk = np.stack(np.unravel_index(used, shape_pts), axis=1).astype(np.float64)
    verts = lo + (ijk - 1.0) * h
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=0).astype(np.int64)
    return verts, faces


def _resample_polyline(pts: np.ndarray, h: float) -> np.ndarray:
    """Resample a polyline (K, 2) at equal arc-length steps of at most ``h``; keeps both ends."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(1, int(math.ceil(s[-1] / h - 1e-9)))
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def _ring_count(r: float, h: float) -> int:
    """Vertices of a ring of radius ``r``: a multiple of 4 (so the ring hits +-x and +-y exactly)."""
    if r < 1e-9:
        return 1
    return max(8, 4 * int(math.ceil(2.0 * math.pi * r / (4.0 * h))))


def _stitch(a: np.ndarray, b: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangulate the band between two closed rings of vertex ids (angles ascending from 0).

    A ring of one id is a pole (fan).  Degenerate triangles are dropped.
    """
    m, n = len(a), len(b)
    tris = []
    i = j = 0
    while i < m or j < n:
        adv_a = j >= n or (i < m and (i + 1) / m <= (j + 1) / n)
        if adv_a:
            t = (a[i % m], a[(i + 1) % m], b[j % n])
            i += 1
        else:
            t = (a[i % m], b[(j + 1) % n], b[j % n])
            j += 1
        if len({int(t[0]), int(t[1]), int(t[2])}) == 3:
            tris.append(t)
    return tris


def revolve(pieces, h: float):
    """Closed surface of revolution about z from a profile made of pieces.

    pieces: list of (K_i, 2) arrays of (r, z) mm, consecutive pieces sharing their joint point;
    the profile must start and end on the axis (r = 0).  Each piece is resampled at steps <= h.
    Returns vertices (V, 3), faces (F, 3) int64 (winding not yet checked), and per-vertex
    ``r`` (V,), ``z`` (V,), ``phi`` (V,) angle in [0, 2 pi), ``piece`` (V,) int (a joint belongs
    to the earlier piece).
    """
    prof, pid = [], []
    for k, p in enumerate(pieces):
        q = _resample_polyline(np.asarray(p, dtype=np.float64), h)
        if prof:
            q = q[1:]
        prof.append(q)
        pid += [k] * len(q)
    prof = np.concatenate(prof, axis=0)
    pid = np.asarray(pid)
    if prof[0, 0] > 1e-9 or prof[-1, 0] > 1e-9:
        raise ValueError("profile must start and end on the axis")
    prof[0, 0] = prof[-1, 0] = 0.0
    verts, rr, zz, ph, pc, rings = [], [], [], [], [], []
    count = 0
    for (r, z), k in zip(prof, pid):
        nr = _ring_count(r, h)
        phi = 2.0 * np.pi * np.arange(nr) / nr
        verts.append(np.stack([r * np.cos(phi), r * np.sin(phi), np.full(nr, z)], axis=1))
        rr.append(np.full(nr, r))
        zz.append(np.full(nr, z))
        ph.append(phi)
        pc.append(np.full(nr, k))
        rings.append(np.arange(count, count + nr))
        count += nr
    tris = []
    for ra, rb in zip(rings[:-1], rings[1:]):
        tris += _stitch(ra, rb)
    return (np.concatenate(verts), np.asarray(tris, dtype=np.int64), np.concatenate(rr),
            np.concatenate(zz), np.concatenate(ph), np.concatenate(pc))


def tube(path: np.ndarray, binormal: np.ndarray, t1: float, t2: float, nseg: int):
    """Closed tube with an elliptic cross-section along a planar path, both ends capped.

    path: (K, 3) centre-line points mm; binormal: (3,) unit normal of the path's plane;
    t1: half-thickness in the path's plane, t2: half-width along ``binormal`` (mm); nseg: points
    per cross-section.  Returns vertices (V, 3) and faces (F, 3) (winding not yet checked).
    """
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    nrm = np.cross(binormal, tang)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    al = 2.0 * np.pi * np.arange(nseg) / nseg
    rings = (path[:, None, :] + t1 * np.cos(al)[None, :, None] * nrm[:, None, :]
             + t2 * np.sin(al)[None, :, None] * binormal[None, None, :])
    K = len(path)
    verts = np.concatenate([rings.reshape(-1, 3), path[[0, -1]]], axis=0)
    ids = np.arange(K * nseg).reshape(K, nseg)
    tris = []
    for k in range(K - 1):
        tris += _stitch(ids[k], ids[k + 1])
    tris += _stitch(np.array([K * nseg]), ids[0])
    tris += _stitch(ids[-1], np.array([K * nseg + 1]))
    return verts, np.asarray(tris, dtype=np.int64)


def orient_outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces of one closed, consistently wound shell, flipped if needed so the volume is positive.

    The builders in this module wind every triangle of a shell the same way by construction; only the
    global sign is checked here (signed volume by the divergence theorem).
    """
    f = np.asarray(faces, dtype=np.int64)
    tri = verts[f]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    return f if vol > 0 else f[:, ::-1].copy()


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: vertices (V, 3) on the unit sphere, faces (F, 3) int64, consistently wound."""
    g = (1.0 + math.sqrt(5.0)) / 2.0
    V = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                  [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=np.float64)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(subdivisions):
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])  # (3F, 2): ab, bc, ca
        uniq, inv = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True)
        mid = V[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = inv.reshape(-1) + len(V)
        nf = len(F)
        ab, bc, ca = m[:nf], m[nf:2 * nf], m[2 * nf:]
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        F = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                            np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)])
        V = np.concatenate([V, mid])
    return V, F


def _vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit vertex normals (V, 3): area-weighted sum of the adjacent face normals."""
    tri = verts[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    bad = ln[:, 0] < 1e-12
    ln[bad] = 1.0
    vn = vn / ln
    if bad.any():  # isolated vertex: fall back to the radial direction
        d = verts[bad] - verts.mean(axis=0)
        vn[bad] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return vn


def finish(obj_id: int, verts: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> ObjectModel:
    """Centre the bounding box on the origin, compute normals, freeze the arrays."""
    verts = np.asarray(verts, dtype=np.float64)
    centre = 0.5 * (verts.min(axis=0) + verts.max(axis=0))
    verts = verts - centre
    faces = np.asarray(faces, dtype=np.int64)
    normals = _vertex_normals(verts, faces)
    colors = np.clip(np.round(np.asarray(colors, dtype=np.float64)), 0, 255).astype(np.uint8)
    for a in (verts, faces, normals, colors):
        a.flags.writeable = False
    return ObjectModel(obj_id=obj_id, vertices=verts, faces=faces, vertex_normals=normals, vertex_colors=colors)


def in_box(p: np.ndarray, b, tol: float = 1e-6) -> np.ndarray:
    return ((p[:, 0] >= b[0] - tol) & (p[:, 0] <= b[1] + tol) & (p[:, 1] >= b[2] - tol)
            & (p[:, 1] <= b[3] + tol) & (p[:, 2] >= b[4] - tol) & (p[:, 2] <= b[5] + tol))


def arc(centre, radius, a0, a1, n: int = 64) -> np.ndarray:
    """Dense polyline (n, 2) of an arc in the (r, z) plane; angles in radians from +r towards +z."""
    a = np.linspace(a0, a1, n)
    return np.stack([centre[0] + radius[0] * np.cos(a), centre[1] + radius[1] * np.sin(a)], axis=1)
