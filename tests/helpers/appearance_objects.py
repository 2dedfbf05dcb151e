"""Objects and a toy backend shared by the appearance tests (tests/features/appearance/)."""

import numpy as np
import torch
import trimesh

from flose.features.appearance.backend import BaseBackend
from flose.types import ObjectModel


def coloured_cube(size=100.0, obj_id=1):
    """A cube, one colour per face, each face striped (its own stripe direction and period); flat colours
    per triangle (unshared vertices), so both colour and local structure tell the faces apart."""
    m = trimesh.creation.box(extents=(size,) * 3).subdivide().subdivide().subdivide().subdivide()
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    n = np.asarray(m.face_normals)
    V2 = V[F].reshape(-1, 3)
    F2 = np.arange(len(V2), dtype=np.int64).reshape(-1, 3)
    base = np.array([[230, 40, 40], [40, 200, 40], [40, 60, 230], [230, 220, 40], [220, 40, 220], [40, 220, 220]], float)
    a = np.abs(n).argmax(1)
    cls = a * 2 + (n[np.arange(len(n)), a] < 0)
    c = V[F].mean(1)
    inface = np.where(a[:, None] == 0, c[:, [1, 2]], np.where(a[:, None] == 1, c[:, [0, 2]], c[:, [0, 1]]))
    ang = np.radians([0, 30, 60, 90, 120, 150])
    period = np.array([50, 33, 25, 40, 20, 30.0]) * size / 100
    d = np.stack([np.cos(ang), np.sin(ang)], 1)[cls]
    stripe = (np.floor((inface * d).sum(1) / (period[cls] / 2)) % 2)[:, None]
    col = np.clip(base[cls] * (0.45 + 0.55 * stripe), 0, 255).astype(np.uint8)
    return ObjectModel(obj_id=obj_id, vertices=V2, faces=F2, vertex_colors=np.repeat(col, 3, axis=0))


def surface_points(model, n, seed=0):
    tm = trimesh.Trimesh(model.vertices, model.faces, process=False)
    pts, _ = trimesh.sample.sample_surface_even(tm, n, seed=seed)
    return np.asarray(pts, dtype=np.float64)


class PatchMean(BaseBackend):
    """Test backend: feature = mean grey level (0..255) of each 14 x 14 patch, like a ViT's grid."""

    name = "patchmean"
    dim = 1
    stride = 14.0
    offset = 6.5
    size_multiple = 14

    def __init__(self, arg=None, input_size=112):
        self.input_size = input_size

    def _forward(self, x):
        return torch.nn.functional.avg_pool2d(x.mean(1, keepdim=True) * 255.0, 14).numpy()
