"""Mesh math (no file I/O): surface colour lookup, BOP ``models_info`` values (diameter, bounding box), and
the identity of a mesh (fingerprint for "was this checkpoint trained on this object?")."""

from __future__ import annotations

import hashlib

import numpy as np

from flose.types import ModelInfo, ObjectModel, Symmetries


def mesh_fingerprint(model: ObjectModel) -> str:
    """Identity of a mesh for "was this checkpoint trained on this object?": a hash of the vertices
    (rounded to 0.01 mm) and faces. Robust to re-reading the same PLY; any edit of the mesh changes it."""
    h = hashlib.sha256()
    h.update(np.round(np.asarray(model.vertices, dtype=np.float64), 2).astype(np.float32).tobytes())
    h.update(np.asarray(model.faces, dtype=np.int32).tobytes())
    return h.hexdigest()[:16]


def hash_arrays(*arrays) -> str:
    """sha256 hex digest of arrays (dtype, shape and bytes; None allowed): an exact content key."""
    h = hashlib.sha256()
    for a in arrays:
        if a is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def mesh_content_hash(model: ObjectModel) -> str:
    """Exact identity of a mesh and its colours/texture, bit for bit: the key of caches whose content depends on
    the rendered appearance (unlike :func:`mesh_fingerprint`, which rounds and ignores colour on purpose)."""
    return hash_arrays(np.asarray(model.vertices, np.float64), np.asarray(model.faces, np.int64),
                        model.vertex_colors, model.uv, model.texture)


def compute_model_info(model: ObjectModel, symmetries: Symmetries) -> ModelInfo:
    """BOP ``models_info`` values of a model.

    diameter: max distance between two vertices (mm), computed over the vertices of the convex
    hull (the maximum is always attained there), as ``bop_toolkit``'s ``calc_pts_diameter``.
    min_xyz (3,) and size_xyz (3,): axis-aligned bounding box of the vertices (mm).
    """
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    pts = np.asarray(model.vertices, dtype=np.float64)
    if len(pts) == 0:
        raise ValueError(f"object {model.obj_id}: model has no vertices")
    cand = pts
    if len(pts) >= 4:
        try:
            cand = pts[ConvexHull(pts).vertices]
        except Exception:  # flat or degenerate point set: use all vertices
            cand = pts
    diameter = float(pdist(cand).max()) if len(cand) > 1 else 0.0
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return ModelInfo(obj_id=int(model.obj_id), diameter=diameter, min_xyz=lo, size_xyz=hi - lo,
                     symmetries=symmetries)


def model_color_at(model: ObjectModel, face_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Albedo (N,3) float in [0,1] at surface points given by face ids (N,) and barycentrics (N,2).

    Barycentrics follow Open3D's ``primitive_uvs``: point = (1-a-b) v0 + a v1 + b v2.
    Falls back to light grey when the model has neither vertex colours nor a texture.
    """
    n = len(face_ids)
    if n == 0:
        return np.zeros((0, 3))
    tri = model.faces[face_ids]
    w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
    if model.vertex_colors is not None:
        c = model.vertex_colors[tri].astype(np.float64) / 255.0  # (N,3,3)
        return np.einsum("nk,nkc->nc", w, c)
    if model.uv is not None and model.texture is not None:
        uv = np.einsum("nk,nkc->nc", w, model.uv[tri])
        h, wd = model.texture.shape[:2]
        x = np.clip((uv[:, 0] % 1.0) * (wd - 1), 0, wd - 1).round().astype(int)
        y = np.clip((1.0 - (uv[:, 1] % 1.0)) * (h - 1), 0, h - 1).round().astype(int)
        return model.texture[y, x].astype(np.float64) / 255.0
    return np.full((n, 3), 0.7)
