"""Query-side appearance features: the object model rendered from many views, pooled onto the query points.

The object model is rendered from ``n_views`` viewpoints (:func:`query_views`, once per object; the
result can be cached on disk by :mod:`flose.features.appearance.cache`), the backend runs on every
rendering, each rendered pixel's feature goes to the query point nearest to the surface point it sees
(``RenderOutput.model_xyz``), and the features are averaged per point over all pixels of all views.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree

from flose.features.appearance.backend import AppearanceBackend, BaseBackend
from flose.features.appearance.cache import cache_entry, load_entry, save_entry
from flose.features.appearance.dense import bilinear_weights
from flose.features.appearance.registry import make_backend
from flose.geometry.render import Light, Renderer
from flose.geometry.rigid import axis_angle_to_R, look_at
from flose.types import ObjectModel

__all__ = ["QueryFeatures", "ViewSettings", "query_features", "query_views"]


@dataclass(frozen=True)
class ViewSettings:
    """How the query object is rendered and how pixels are pooled onto points.

    n_views: viewpoints, Fibonacci directions on the sphere around the bbox centre, each with a
        deterministic random roll about the optical axis (so in-plane rotations are covered too).
    image_size: square rendering side (px); None = ``backend.input_size`` (renderings are fed to the
        backend without resizing, like the target crops).
    fill: fraction of the image side covered by the bounding sphere's diameter.
    distance: camera distance in bounding radii (perspective strength).
    n_lights: lighting settings cycled over the views (view i uses setting ``i % n_lights``).
    radius: pixels whose surface point is farther than this (mm) from every query point are
        dropped; None = 2 x the median nearest-neighbour spacing of the query points.
    pixel_step: use every k-th pixel in u and v (1 = all).
    seed: roll angles.
    """

    n_views: int = 32
    image_size: int | None = None
    fill: float = 0.85
    distance: float = 3.0
    n_lights: int = 3
    radius: float | None = None
    pixel_step: int = 1
    seed: int = 0


_LIGHTS = (
    dict(direction=(0.3, 0.5, 1.0), intensity=0.8, ambient=0.35),
    dict(direction=(-0.6, -0.2, 1.0), intensity=0.7, ambient=0.45),
    dict(direction=(0.0, 0.0, 1.0), intensity=0.5, ambient=0.6),
    dict(direction=(0.8, -0.5, 0.6), intensity=0.9, ambient=0.25),
)


def _fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _bounding_sphere(model: ObjectModel) -> tuple[np.ndarray, float]:
    V = np.asarray(model.vertices, dtype=np.float64)
    c = 0.5 * (V.min(0) + V.max(0))
    return c, float(np.linalg.norm(V - c, axis=1).max())


def query_views(model: ObjectModel, settings: ViewSettings, image_size: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, int]]:
    """The viewpoints of :func:`query_features`: [(K (3,3), R (3,3), t (3,) mm, light index), ...]."""
    c, r = _bounding_sphere(model)
    d = settings.distance * r
    S = int(image_size)
    f = settings.fill * S / (2.0 * math.tan(math.asin(1.0 / settings.distance)))
    K = np.array([[f, 0.0, (S - 1) / 2.0], [0.0, f, (S - 1) / 2.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(settings.seed)
    rolls = rng.uniform(0.0, 2.0 * math.pi, settings.n_views)
    views = []
    for i, dirn in enumerate(_fibonacci_sphere(settings.n_views)):
        R, t = look_at(c + d * dirn, c, up=(0.0, 0.0, 1.0))
        Rz = axis_angle_to_R([0.0, 0.0, 1.0], rolls[i])
        views.append((K, Rz @ R, Rz @ t, i % max(1, settings.n_lights)))
    return views


class QueryFeatures(NamedTuple):
    """features: (N, G) float32 (unseen points hold the mean feature of the seen ones).
    counts: (N,) int64 pixels pooled per point.  coverage: fraction of points seen at least once."""

    features: np.ndarray
    counts: np.ndarray
    coverage: float

    @property
    def n_unseen(self) -> int:
        return int((self.counts == 0).sum())


def _default_radius(points: np.ndarray) -> float:
    if len(points) < 2:
        return float("inf")
    d, _ = cKDTree(points).query(points, k=2)
    return 2.0 * float(np.median(d[:, 1]))


def query_features(backend: AppearanceBackend | str, model: ObjectModel, points: np.ndarray, n_views: int = 32,
                   image_size: int | None = None, cache_dir: str | Path | None = None,
                   settings: ViewSettings | None = None, renderer=None) -> QueryFeatures:
    """Multi-view appearance features of query points (model frame, mm): (N, 3) -> :class:`QueryFeatures`.

    Renders ``model`` (shaded, black background) from ``n_views`` viewpoints (:func:`query_views`),
    runs the backend on every rendering, assigns the feature of every object pixel to the query point
    nearest to the model point the pixel sees (KD-tree, within ``settings.radius``; only visible surface
    is rendered, so visibility is implicit) and averages per point over all pixels and views.  Points
    never seen get the mean feature (``counts == 0``; ``coverage`` = seen fraction).

    settings: full :class:`ViewSettings`; when given, ``n_views`` and ``image_size`` are ignored.
    cache_dir: when set, results are cached there (safetensors, atomic writes) per
        (object, backend identity, settings, points); a hit does not run the backend.
    renderer: an existing :class:`flose.geometry.render.Renderer` holding ``model`` (else one is built).
    """
    backend = make_backend(backend)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if settings is None:
        settings = ViewSettings(n_views=n_views, image_size=image_size)
    S = int(settings.image_size or backend.input_size)

    path = key = None
    if cache_dir is not None:
        path, key = cache_entry(cache_dir, backend, model, points, {**asdict(settings), "image_size": S})
        hit = load_entry(path, key)
        if hit is not None:
            return QueryFeatures(*hit)

    result = _compute_query_features(backend, model, points, settings, S, renderer)
    if path is not None:
        save_entry(path, key, result.features, result.counts, result.coverage)
    return result


def _compute_query_features(backend, model, points, settings: ViewSettings, S: int, renderer) -> QueryFeatures:
    if renderer is None or not renderer.has(model.obj_id):
        renderer = Renderer([model])
    radius = settings.radius if settings.radius is not None else _default_radius(points)
    tree = cKDTree(points)
    N = len(points)
    sums = torch.zeros((N, backend.dim), dtype=torch.float64)
    counts = np.zeros(N, dtype=np.int64)
    views = query_views(model, settings, S)
    lights = [Light(direction=np.asarray(l["direction"], dtype=np.float64), intensity=l["intensity"], ambient=l["ambient"])
              for l in _LIGHTS]
    step = max(1, int(settings.pixel_step))
    bs = max(1, int(getattr(backend, "batch_size", 8)))
    for s in range(0, len(views), bs):
        batch = views[s:s + bs]
        renders = [renderer.render(K, S, S, [(model.obj_id, R, t)], shade=True, lights=[lights[li % len(lights)]])
                   for K, R, t, li in batch]
        feats = backend.dense(np.stack([r.rgb for r in renders]))
        generic = getattr(type(backend), "sample", None) is BaseBackend.sample  # else: the backend samples itself
        for b, r in enumerate(renders):
            hit = r.depth > 0
            if step > 1:
                sub = np.zeros_like(hit)
                sub[::step, ::step] = True
                hit &= sub
            v, u = np.nonzero(hit)
            if len(u) == 0:
                continue
            d, idx = tree.query(r.model_xyz[v, u].astype(np.float64), distance_upper_bound=radius)
            ok = np.isfinite(d)
            if not ok.any():
                continue
            uv, idx = np.stack([u[ok], v[ok]], axis=1), idx[ok]
            counts += np.bincount(idx, minlength=N)
            if generic:
                # sum_p f(p) = sum_p sum_c w_pc F_c = (A @ F) with A[point, cell] = summed bilinear weights:
                # never materialises (pixels x G); the same sum as sampling each pixel, up to float32 rounding.
                cells, wts = bilinear_weights(feats, uv)
                Gm, hh, ww = feats.maps.shape[1:]
                A = coo_matrix((wts.ravel(), (np.repeat(idx, 4), cells.ravel())), shape=(N, hh * ww)).tocsr()
                rows = np.unique(idx)
                Fm = feats.maps[b].reshape(Gm, hh * ww).T.astype(np.float64)
                sums[torch.from_numpy(rows)] += torch.from_numpy(A[rows] @ Fm)
            else:
                for s0 in range(0, len(uv), 8192):
                    f = backend.sample(feats, uv[s0:s0 + 8192], b)
                    sums.index_add_(0, torch.from_numpy(idx[s0:s0 + 8192]), torch.from_numpy(np.asarray(f, np.float64)))
    seen = counts > 0
    feats = np.zeros((N, backend.dim), dtype=np.float32)
    if seen.any():
        mean = (sums[torch.from_numpy(seen)] / torch.from_numpy(counts[seen]).double()[:, None]).numpy()
        feats[seen] = mean
        feats[~seen] = mean.mean(0)
    return QueryFeatures(features=feats, counts=counts, coverage=float(seen.mean()) if N else 0.0)
