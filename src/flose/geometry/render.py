"""CPU ray-casting renderer (Open3D ``RaycastingScene``, Embree; headless, no OpenGL).

Each object's BVH is built once, in its model frame; a render transforms the camera rays into
each model frame (``o = -R^T t``, ``d = R^T d_cam``), so posing an object costs nothing. Several
objects and an optional support plane are composited by z-buffer. Every output is per pixel:

* ``depth``: z-depth in mm (0 = nothing hit), float32 (H, W)
* ``inst``: index into the ``objects`` list that was rendered (-1 = none / plane = -2), int32
* ``face``: triangle id of the hit on that object (-1 = none), int64
* ``model_xyz``: hit point in that object's model frame, mm (H, W, 3) float32 (NaN where none)
* ``normal_cam``: unit surface normal in the camera frame (H, W, 3) float32
* ``bary``: barycentric coordinates of the hit in its triangle (H, W, 2) float32
* ``rgb``: shaded colour (H, W, 3) uint8 when ``shade=True`` (:func:`shade_pixels`)

Rays go through ``K^-1 [u + o, v + o, 1]`` with ``o = pixel_offset``: 0 (default) samples integer pixel
coordinates as pixel centres (OpenCV); 0.5 reproduces OpenGL renderers such as the BOP toolkit's.
Speed: ``python -m benchmarks.bench_render`` (docs/speed.md#other-commands).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flose.errors import import_open3d
from flose.geometry.mesh import model_color_at
from flose.types import ObjectModel
from flose.geometry.camera import pixel_rays


@dataclass
class Light:
    """Directional light: ``direction`` (3,) in the camera frame pointing *from* the light, intensity >= 0."""

    direction: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.5, 1.0]))
    intensity: float = 0.8
    ambient: float = 0.35


@dataclass
class RenderOutput:
    depth: np.ndarray
    inst: np.ndarray
    face: np.ndarray
    model_xyz: np.ndarray
    normal_cam: np.ndarray
    rgb: np.ndarray | None
    window: tuple[int, int, int, int]  # (x0, y0, x1, y1) of the rendered region in the full image
    bary: np.ndarray | None = None  # (h, w, 2) float32 barycentrics (a, b): p = (1-a-b) v0 + a v1 + b v2


def shade_pixels(albedo: np.ndarray, normals: np.ndarray, view: np.ndarray, lights: list[Light], ks: float = 0.0,
                 shininess: float = 20.0, lit: list | None = None) -> np.ndarray:
    """Lambert + ambient shading, plus an optional Blinn-Phong highlight of strength ``ks``.

    albedo (N,3) in [0,1]; normals (N,3) unit (flipped here to face the viewer); view (N,3) unit,
    from the surface towards the camera; lit: per light None (unshadowed) or (N,) factors in [0,1].
    Ambient = the largest ``Light.ambient``. Returns linear radiance (N,3) float32 (not clipped).
    """
    n = np.asarray(normals, dtype=np.float32).copy()
    view = np.asarray(view, dtype=np.float32)
    ndv = np.einsum("ij,ij->i", n, view)
    n[ndv < 0] *= -1
    amb = max(l.ambient for l in lights)
    diff = np.zeros(len(n), dtype=np.float32)
    spec = np.zeros(len(n), dtype=np.float32) if ks > 0 else None
    for i, l in enumerate(lights):
        ld = -np.asarray(l.direction, dtype=np.float64)
        ld = (ld / np.linalg.norm(ld)).astype(np.float32)
        nl = np.maximum(n @ ld, 0.0)
        f = np.float32(l.intensity) if lit is None or lit[i] is None else np.float32(l.intensity) * lit[i]
        diff += f * nl
        if spec is not None:
            h = view + ld[None]
            h /= np.maximum(np.sqrt(np.einsum("ij,ij->i", h, h)), np.float32(1e-12))[:, None]
            spec += np.float32(ks) * f * np.maximum(np.einsum("ij,ij->i", n, h), 0.0) ** np.float32(shininess) * (nl > 0)
    out = np.asarray(albedo, dtype=np.float32) * (np.float32(amb) + diff)[:, None]
    if spec is not None:
        out += spec[:, None]
    return out


class ModelScene:
    """One object's BVH in its model frame (Open3D works in float32; mm keep ~1e-4 mm precision)."""

    def __init__(self, model: ObjectModel):
        o3d = import_open3d()

        self.model = model
        self.bounds = np.stack([model.vertices.min(0), model.vertices.max(0)])  # (2, 3) mm, min and max corner
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(model.vertices.astype(np.float32)),
            o3d.core.Tensor(model.faces.astype(np.uint32)),
        )

    def cast_t(self, rays: np.ndarray, nthreads: int = 0) -> np.ndarray:
        """Hit distance only: rays (P, 6) float32 ``[o, d]`` in the model frame -> (P,) float32 (inf = no hit).
        nthreads: ray-casting threads (0 = Open3D's choice); the values do not depend on it."""
        o3d = import_open3d()

        return self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)["t_hit"].numpy()

    def cast(self, origins: np.ndarray, dirs: np.ndarray):
        o3d = import_open3d()

        rays = np.empty((len(dirs), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        uvs = ans["primitive_uvs"].numpy()
        nrm = ans["primitive_normals"].numpy()
        hit = np.isfinite(t_hit)
        prim[~hit] = -1
        return t_hit, prim, uvs, nrm, hit


class Renderer:
    """Renders posed object models. Build once per set of models; render many poses cheaply.

    models: the objects, keyed by obj_id. ``ray_threads``: threads of :meth:`render_depth_batch`'s ray cast (0 =
    Open3D's choice; 1 in each process of a parallel evaluation).
    """

    ray_threads: int = 0

    def __init__(self, models: dict[int, ObjectModel] | list[ObjectModel]):
        if isinstance(models, dict):
            models = list(models.values())
        self._scenes: dict[int, ModelScene] = {}
        for m in models:
            self.add_model(m)

    def add_model(self, model: ObjectModel) -> None:
        self._scenes[int(model.obj_id)] = ModelScene(model)

    def has(self, obj_id: int) -> bool:
        return int(obj_id) in self._scenes

    def model(self, obj_id: int) -> ObjectModel:
        return self._scenes[int(obj_id)].model

    def render(
        self,
        K: np.ndarray,
        width: int,
        height: int,
        objects: list[tuple[int, np.ndarray, np.ndarray]],
        window: tuple[int, int, int, int] | None = None,
        plane: tuple[np.ndarray, float, np.ndarray | None] | None = None,
        shade: bool = False,
        lights: list[Light] | None = None,
        pixel_offset: float = 0.0,
        want_geometry: bool = True,
    ) -> RenderOutput:
        """Ray-cast ``objects`` = [(obj_id, R (3,3), t (3,) mm), ...] in one camera.

        window: ``(x0, y0, x1, y1)`` sub-image to render (x1, y1 exclusive); default the whole image.
        plane: optional support plane ``(normal_cam (3,), offset_mm, albedo (3,) float or None)``,
            the points x with ``normal . x = offset``; rendered with a checker texture when shaded.
        """
        x0, y0, x1, y1 = window if window is not None else (0, 0, width, height)
        h, w = y1 - y0, x1 - x0
        ys, xs = np.mgrid[y0:y1, x0:x1]
        d_cam = pixel_rays(K, xs.ravel(), ys.ravel(), pixel_offset).astype(np.float32)  # (P,3), z = 1
        P = d_cam.shape[0]
        best = np.full(P, np.inf)
        inst = np.full(P, -1, dtype=np.int32)
        face = np.full(P, -1, dtype=np.int64)
        bary = np.zeros((P, 2), dtype=np.float32)
        nrm_model = np.zeros((P, 3), dtype=np.float32)
        for k, (obj_id, R, t) in enumerate(objects):
            sc = self._scenes[int(obj_id)]
            R = np.asarray(R, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64).reshape(3)
            o_m = (-R.T @ t).astype(np.float32)
            d_m = d_cam @ R.astype(np.float32)  # rows: R^T d
            t_hit, prim, uvs, nrm, hit = sc.cast(np.broadcast_to(o_m, d_m.shape), d_m)
            closer = hit & (t_hit < best)
            best[closer] = t_hit[closer]
            inst[closer] = k
            face[closer] = prim[closer]
            bary[closer] = uvs[closer]
            # model-frame normal -> camera frame later
            nrm_model[closer] = (nrm[closer] @ R.T)
        if plane is not None:
            n, off, _ = plane
            n = np.asarray(n, dtype=np.float64)
            denom = d_cam @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                tp = off / denom
            ok = np.isfinite(tp) & (tp > 0) & (tp < best)
            best[ok] = tp[ok]
            inst[ok] = -2
            face[ok] = -1
            nrm_model[ok] = (n * -np.sign(off)).astype(np.float32)
        hitmask = np.isfinite(best)
        depth = np.where(hitmask, best, 0.0).astype(np.float32)  # z = t because d_z = 1
        model_xyz = np.full((P, 3), np.nan, dtype=np.float32)
        normal_cam = np.zeros((P, 3), dtype=np.float32)
        normal_cam[hitmask] = nrm_model[hitmask]
        if want_geometry or shade:
            pts_cam = d_cam * np.where(hitmask, best, 0.0)[:, None]
            for k, (obj_id, R, t) in enumerate(objects):
                sel = inst == k
                if sel.any():
                    R = np.asarray(R, dtype=np.float64)
                    model_xyz[sel] = (pts_cam[sel] - np.asarray(t).reshape(1, 3)) @ R
        rgb = None
        if shade:
            rgb = self._shade(objects, inst, face, bary, normal_cam, d_cam, hitmask, plane, lights, model_xyz,
                              pts_cam if (want_geometry or shade) else None)
            rgb = rgb.reshape(h, w, 3)
        return RenderOutput(
            depth=depth.reshape(h, w),
            inst=inst.reshape(h, w),
            face=face.reshape(h, w),
            model_xyz=model_xyz.reshape(h, w, 3),
            normal_cam=normal_cam.reshape(h, w, 3),
            rgb=rgb,
            window=(x0, y0, x1, y1),
            bary=bary.reshape(h, w, 2),
        )

    def _shade(self, objects, inst, face, bary, normal_cam, d_cam, hitmask, plane, lights, model_xyz, pts_cam):
        P = inst.shape[0]
        albedo = np.zeros((P, 3))
        for k, (obj_id, _, _) in enumerate(objects):
            sel = np.nonzero(inst == k)[0]
            if len(sel):
                albedo[sel] = model_color_at(self._scenes[int(obj_id)].model, face[sel], bary[sel].astype(np.float64))
        sel = np.nonzero(inst == -2)[0]
        if len(sel) and plane is not None:
            base = np.asarray(plane[2] if plane[2] is not None else (0.55, 0.5, 0.45), dtype=np.float64)
            p = pts_cam[sel]
            # checker pattern of 40 mm cells in a plane-aligned basis
            n = np.asarray(plane[0], dtype=np.float64)
            a = np.cross(n, [1.0, 0.0, 0.0])
            if np.linalg.norm(a) < 1e-3:
                a = np.cross(n, [0.0, 1.0, 0.0])
            a /= np.linalg.norm(a)
            b = np.cross(n, a)
            c = (np.floor(p @ a / 40.0) + np.floor(p @ b / 40.0)) % 2
            albedo[sel] = base[None] * (0.8 + 0.2 * c[:, None])
        view = -d_cam / np.linalg.norm(d_cam, axis=1, keepdims=True)
        col = shade_pixels(albedo, normal_cam, view, lights or [Light()])
        col[~hitmask] = 0.0
        return (np.clip(col, 0.0, 1.0) * 255).round().astype(np.uint8)

    def render_depth(self, obj_id: int, R, t, K, width: int, height: int, window=None, pixel_offset: float = 0.0):
        """Depth only (z mm, 0 = background) of one object, (h, w) float32 over ``window``."""
        out = self.render(K, width, height, [(obj_id, R, t)], window=window, pixel_offset=pixel_offset,
                          want_geometry=False)
        return out.depth

    def render_depth_batch(self, obj_id: int, Rs, ts, K, windows, pixel_offset: float = 0.0) -> list[np.ndarray]:
        """Depth only of one object in N poses, each over its own window, with one ray cast for all.

        Rs (N, 3, 3), ts (N, 3) mm; windows: N ``(x0, y0, x1, y1)`` (x1, y1 exclusive, non-empty). Returns N
        (h_i, w_i) float32 z-depth maps (mm, 0 = background), equal bit for bit to :meth:`render_depth` of each pose
        over the same window (same rays, same float32 products; only the cast is shared).
        """
        sc = self._scenes[int(obj_id)]
        K = np.asarray(K, dtype=np.float64)
        windows = [tuple(int(v) for v in w) for w in windows]
        if not windows:
            return []
        # the rays of the union of the windows, once (each pixel's ray depends on that pixel only)
        ux0, uy0 = min(w[0] for w in windows), min(w[1] for w in windows)
        ux1, uy1 = max(w[2] for w in windows), max(w[3] for w in windows)
        ys, xs = np.mgrid[uy0:uy1, ux0:ux1]
        d_all = pixel_rays(K, xs, ys, pixel_offset).astype(np.float32)  # (h, w, 3)
        parts, shapes = [], []
        for R, t, (x0, y0, x1, y1) in zip(Rs, ts, windows):
            R = np.asarray(R, dtype=np.float64)
            t = np.asarray(t, dtype=np.float64).reshape(3)
            d_cam = d_all[y0 - uy0:y1 - uy0, x0 - ux0:x1 - ux0].reshape(-1, 3)
            rays = np.empty((len(d_cam), 6), dtype=np.float32)
            rays[:, :3] = (-R.T @ t).astype(np.float32)
            rays[:, 3:] = d_cam @ R.astype(np.float32)
            parts.append(rays)
            shapes.append((y1 - y0, x1 - x0))
        t_hit = sc.cast_t(np.concatenate(parts) if len(parts) > 1 else parts[0], self.ray_threads)
        depth = np.where(np.isfinite(t_hit), t_hit, np.float32(0.0)).astype(np.float32)
        out, p0 = [], 0
        for h, w in shapes:
            out.append(depth[p0:p0 + h * w].reshape(h, w))
            p0 += h * w
        return out
