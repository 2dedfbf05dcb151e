"""Point-cloud utilities: mesh surface sampling, normals by PCA (Open3D), subsampling. Units: mm."""

from __future__ import annotations

import numpy as np

from flose.errors import import_open3d
from flose.types import ObjectModel


def sample_surface(model: ObjectModel, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform random points on the mesh surface.

    Returns ``(points (n,3) mm, normals (n,3) unit, face_ids (n,))``. Normals are the face normals
    (oriented by the face winding).
    """
    V, F = model.vertices, model.faces
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    if area.sum() <= 0:
        raise ValueError("mesh has zero surface area")
    fid = rng.choice(len(F), size=n, p=area / area.sum())
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w0, w1, w2 = 1 - r1, r1 * (1 - r2), r1 * r2
    pts = w0[:, None] * a[fid] + w1[:, None] * b[fid] + w2[:, None] * c[fid]
    nrm = cr[fid] / np.maximum(np.linalg.norm(cr[fid], axis=1, keepdims=True), 1e-12)
    return pts, nrm, fid


def estimate_normals(points: np.ndarray, k: int = 16, towards: np.ndarray | None = None) -> np.ndarray:
    """Unit normals (N,3) by PCA over the ``k`` nearest neighbours (Open3D).

    ``towards``: a viewpoint (3,) the normals are flipped to face (the camera origin for depth
    points); without it the orientation is arbitrary but consistent per call.
    """
    o3d = import_open3d()

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        return np.tile(np.array([0.0, 0.0, -1.0]), (len(pts), 1))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=min(k, len(pts))))
    n = np.asarray(pc.normals).copy()
    if towards is not None:
        flip = ((np.asarray(towards)[None] - pts) * n).sum(1) < 0
        n[flip] *= -1
    return n


def farthest_point_sampling(points: np.ndarray, k: int, rng: np.random.Generator | None = None) -> np.ndarray:
    """Indices (k,) of a farthest-point subsample (greedy, O(N k), vectorised per step)."""
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if k >= n:
        return np.arange(n)
    start = 0 if rng is None else int(rng.integers(n))
    idx = np.empty(k, dtype=np.int64)
    idx[0] = start
    d = np.linalg.norm(pts - pts[start], axis=1)
    for i in range(1, k):
        j = int(np.argmax(d))
        idx[i] = j
        d = np.minimum(d, np.linalg.norm(pts - pts[j], axis=1))
    return idx


def voxel_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per occupied voxel of size ``voxel`` (mm): the point closest to the voxel centre."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, dtype=np.int64)
    q = np.floor(pts / voxel).astype(np.int64)
    centre = (q + 0.5) * voxel
    d = np.linalg.norm(pts - centre, axis=1)
    _, inv = np.unique(q, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.lexsort((d, inv))
    first = np.ones(len(order), dtype=bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    return np.sort(order[first])


def resample_indices(n_have: int, n_want: int, rng: np.random.Generator) -> np.ndarray:
    """Indices giving exactly ``n_want`` points: a random subset, or all points plus random repeats."""
    if n_have <= 0:
        raise ValueError("no points to resample")
    if n_have >= n_want:
        return rng.choice(n_have, size=n_want, replace=False)
    extra = rng.choice(n_have, size=n_want - n_have, replace=True)
    return np.concatenate([rng.permutation(n_have), extra])
