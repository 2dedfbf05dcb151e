"""Image composition: one RGB-D view of a scene, with its BOP ground truth, from :meth:`ImageMaker.make`.

Per image every object and distractor is ray cast once, alone, inside its projected bounding
sphere (:func:`flose.geometry.camera.sphere_bbox`; :class:`flose.geometry.render.Renderer`); the
table and floor are intersected analytically. The images are composited by z-buffer here, and
each object's own depth is what its silhouette mask (``mask/``) and the BOP 2019 visibility
test need, so nothing is cast twice. Shading (Lambert + ambient as in the renderer, plus a weak
Blinn-Phong highlight) is evaluated only on the pixels that survive the z-test.

``scene_gt_info.json`` follows ``bop_toolkit/scripts/calc_gt_info.py``: ``px_count_all`` counts
the silhouette inside the image, ``px_count_valid`` the silhouette pixels with sensor depth,
``px_count_visib`` the visible ones -- a silhouette pixel is visible if its rendered distance
minus the sensor's distance is at most 15 mm, or the sensor has no depth there (``bop19`` mode;
distances along the ray, as the toolkit compares them) -- and ``bbox_obj`` is the box of the
whole silhouette, extending beyond the image for truncated objects (the toolkit renders a padded
image); ``bbox_visib`` is the box of ``mask_visib``. Every object of the scene is annotated in
every image (BOP lists out-of-view instances too, with ``visib_fract`` 0).

The stages of :meth:`ImageMaker.make` run in a fixed order and only the camera, the lights, the
background and the sensor draw from the image's generator, so an image follows from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flose.geometry.camera import pixel_rays, sphere_bbox
from flose.geometry.mesh import model_color_at
from flose.geometry.render import Light, Renderer, shade_pixels
from flose.io.bop import gt_to_json
from flose.synth.config import SynthConfig
from flose.synth.lighting import ShadowMap, sample_lights, shadow_maps, under_table
from flose.synth.scene import Scene, sample_camera
from flose.synth.sensor import camera_rgb, sensor_depth

__all__ = ["ImageMaker", "VISIB_DELTA_MM"]

#: Visibility tolerance of ``calc_gt_info.py`` (``delta = 15`` mm).
VISIB_DELTA_MM = 15.0

#: ``owner`` codes of the pixels that show no item (items are 0, 1, ...: indices into ``scene.placed``).
_BACKGROUND, _FLOOR, _TABLE = -3, -2, -1


@dataclass
class _Frame:
    """The z-buffer of one view while it is composited."""

    zbuf: np.ndarray  # (H, W) float32 z in mm, inf = nothing
    owner: np.ndarray  # (H, W) int8: _BACKGROUND, _FLOOR, _TABLE or the index of the item seen
    plane_xy: dict  # owner code of a plane -> world (x, y) (H, W) of every ray's hit with it
    denom: np.ndarray  # (H, W) n_c . ray: the planes' normal against the pixel rays
    n_c: np.ndarray  # (3,) world +z in the camera frame


@dataclass
class _Cast:
    """One item's ray cast in this view: its pose (model -> camera) and, where it overlaps the image, its
    geometry cropped to the image window ``sl``."""

    R: np.ndarray
    t: np.ndarray
    bbox_obj: list | None  # annotated items: box of the whole silhouette (may extend beyond the image)
    sl: tuple | None = None  # (rows, cols) slices of the image; None: nothing inside the image
    d: np.ndarray | None = None  # z in mm inside sl, 0 = not hit
    face: np.ndarray | None = None
    bary: np.ndarray | None = None
    normal: np.ndarray | None = None


def _bbox(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    """BOP ``calc_2d_bbox``: [x, y, w, h] with w = x_max - x_min; [-1] * 4 when empty."""
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()), int(ys.min())
    return [x0, y0, int(xs.max()) - x0, int(ys.max()) - y0]


class ImageMaker:
    """Renders views of scenes at one image size and intrinsics; the pixel rays are computed once."""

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

    def make(self, scene: Scene, rng: np.random.Generator):
        """One view of ``scene``: ``(rgb (H, W, 3) uint8, depth (H, W) uint16 png units, scene_camera entry,
        scene_gt entries, scene_gt_info entries, [(mask, mask_visib)] per annotated instance)``."""
        cfg, W, H, K = self.cfg, self.W, self.H, self.K
        R_wc, t_wc = sample_camera(rng, cfg, scene, K)
        lights = sample_lights(rng, cfg, R_wc)
        fr = self._planes(scene, R_wc, t_wc)
        casts = self._cast_items(scene, R_wc, t_wc, fr)

        # shading of the surviving pixels (colour planes (3, H*W): flat 1-D scatters are fast)
        rgbp = np.zeros((3, H * W), dtype=np.float32)
        cosf = np.ones(H * W, dtype=np.float32)  # |cos(normal, ray)|, for grazing-angle dropout
        smaps = shadow_maps(cfg, self.renderer, scene, lights, R_wc, t_wc)
        self._shade_planes(scene, lights, smaps, fr, rgbp, cosf)
        self._shade_items(scene, lights, smaps, fr, casts, rgbp, cosf)
        self._background(scene, fr, rgbp, rng)
        rgb = np.ascontiguousarray(rgbp.reshape(3, H, W).transpose(1, 2, 0))
        cosv = cosf.reshape(H, W)
        rgb_u8 = camera_rgb(cfg, rgb, rng)

        clean = np.where(np.isfinite(fr.zbuf), fr.zbuf, 0.0)
        gt_codes = np.array([k for k, pl in enumerate(scene.placed) if pl.gt], dtype=np.int8)
        depth_png = sensor_depth(cfg, clean, cosv, fr.owner, gt_codes, rng)
        sensor = depth_png.astype(np.float32) * np.float32(cfg.depth_scale)  # what read_depth returns

        gts, infos, masks = self._annotate(scene, R_wc, t_wc, casts, sensor)
        cam_entry = {
            "cam_K": [float(v) for v in K.reshape(9)],
            "depth_scale": float(cfg.depth_scale),
            "cam_R_w2c": [float(v) for v in R_wc.reshape(9)],
            "cam_t_w2c": [float(v) for v in np.asarray(t_wc).reshape(3)],
        }
        return rgb_u8, depth_png, cam_entry, gts, infos, masks

    def _planes(self, scene: Scene, R_wc: np.ndarray, t_wc: np.ndarray) -> _Frame:
        """The z-buffer with the table rectangle (world z = 0) and the floor below it, intersected analytically.

        Everything is an affine function of (u, v) over z, so it is computed with (1, W) and (H, 1) broadcasts.
        """
        W, H = self.W, self.H
        n_c = R_wc[:, 2]  # world +z in the camera frame
        denom = self._affine(n_c)  # n_c . ray
        Rt = R_wc.T
        qx = self._affine(Rt[0])  # world x of the ray direction
        qy = self._affine(Rt[1])
        b = Rt @ t_wc
        cam_z = -float(b[2])  # camera centre height in the world
        zbuf = np.full((H, W), np.inf, dtype=np.float32)
        owner = np.full((H, W), _BACKGROUND, dtype=np.int8)
        plane_xy = {}
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for code, z0 in ((_FLOOR, scene.floor_z), (_TABLE, 0.0)):
                if cam_z <= z0:
                    continue
                zz = np.float32(float(n_c @ t_wc) + z0) / denom  # n_c . x_c = n_c . t + z0 on world z = z0
                ok = zz > 1.0  # NaN/inf compare False
                x = zz * qx - np.float32(b[0])
                y = zz * qy - np.float32(b[1])
                if code == _TABLE:
                    lx = x - np.float32(scene.table_c[0])
                    ly = y - np.float32(scene.table_c[1])
                    tr = [float(v) for v in scene.table_R.ravel()]
                    ok &= np.abs(tr[0] * lx + tr[1] * ly) <= float(scene.table_half[0])
                    ok &= np.abs(tr[2] * lx + tr[3] * ly) <= float(scene.table_half[1])
                zbuf[ok] = zz[ok]  # the table (z = 0) is always nearer than the floor below it
                owner[ok] = code
                plane_xy[code] = (x, y)
        return _Frame(zbuf=zbuf, owner=owner, plane_xy=plane_xy, denom=denom, n_c=n_c)

    def _cast_items(self, scene: Scene, R_wc: np.ndarray, t_wc: np.ndarray, fr: _Frame) -> list[_Cast | None]:
        """Cast every item once inside its projected bounding sphere and z-test it into ``fr``.

        Annotated items are cast in the toolkit's padded 3W x 3H canvas, so ``bbox_obj`` covers the part of the
        silhouette outside the image; None: the whole sphere is outside (the padded canvas, for annotated items).
        """
        W, H, K = self.W, self.H, self.K
        casts: list[_Cast | None] = []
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
                casts.append(None)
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
                casts.append(_Cast(R=R, t=t, bbox_obj=bbox_obj))
                continue
            ls = (slice(cy0 - y0, cy1 - y0), slice(cx0 - x0, cx1 - x0))
            sl = (slice(cy0, cy1), slice(cx0, cx1))
            d_in = d[ls]
            casts.append(_Cast(R=R, t=t, bbox_obj=bbox_obj, sl=sl, d=d_in, face=out.face[ls], bary=out.bary[ls],
                               normal=out.normal_cam[ls]))
            sub_z = fr.zbuf[sl]
            closer = (d_in > 0) & (d_in < sub_z)
            sub_z[closer] = d_in[closer]
            fr.owner[sl][closer] = k
        return casts

    def _shade_planes(self, scene: Scene, lights: list[Light], smaps: list[ShadowMap | None], fr: _Frame,
                      rgbp: np.ndarray, cosf: np.ndarray) -> None:
        """Shade the visible table and floor pixels into ``rgbp`` (3, H*W) and set their ``cosf``.

        The plane normal is constant, so each light contributes ``n . l`` times its shadow-map visibility; the
        texture is looked up at the mip level of the pixel's footprint on the plane.
        """
        cos_plane = (np.abs(fr.denom) / self.raynorm).ravel()
        amb = max(l.ambient for l in lights)
        zf, of = fr.zbuf.ravel(), fr.owner.ravel()
        raysf = self.rays.reshape(-1, 3)
        n_up = fr.n_c.astype(np.float32)
        for code, tex in ((_FLOOR, scene.floor_tex), (_TABLE, scene.table_tex)):
            if code not in fr.plane_xy:
                continue
            idx = np.flatnonzero(of == code)
            if len(idx):
                x, y = fr.plane_xy[code]
                xq, yq = x.ravel()[idx], y.ravel()[idx]
                p = np.take(raysf, idx, axis=0) * zf[idx][:, None]
                light = np.full(len(idx), amb, dtype=np.float32)
                for i, l in enumerate(lights):
                    nl = max(0.0, float(-np.asarray(l.direction) @ fr.n_c / np.linalg.norm(l.direction)))
                    if nl <= 0:
                        continue
                    lit = 1.0
                    if smaps[i] is not None:
                        lit = smaps[i].lit(p, n_up)
                        if code == _FLOOR:  # the table shadows the floor (ray to the light through the rectangle)
                            lit = lit * ~under_table(scene, xq, yq, smaps[i].d_w)
                    light += np.float32(l.intensity * nl) * lit
                cp = cos_plane[idx]
                foot = zf[idx] / (np.float32(self.f_mean) * np.maximum(cp, np.float32(1e-3)))  # mm per pixel (long axis)
                alb = tex.lookup(xq, yq, foot)
                for c in range(3):
                    rgbp[c, idx] = alb[:, c] * light
                cosf[idx] = cp

    def _shade_items(self, scene: Scene, lights: list[Light], smaps: list[ShadowMap | None], fr: _Frame,
                     casts: list[_Cast | None], rgbp: np.ndarray, cosf: np.ndarray) -> None:
        """Shade the pixels each item won in the z-test (vertex colours, Lambert + ambient, a highlight set by the
        asset's gloss, shadows) into ``rgbp`` (3, H*W) and set their ``cosf``."""
        W = self.W
        zf = fr.zbuf.ravel()
        viewf = self.view.reshape(-1, 3)
        raysf = self.rays.reshape(-1, 3)
        for k, r in enumerate(casts):
            if r is None or r.sl is None:
                continue
            sl = r.sl
            sel = fr.owner[sl] == k
            if not sel.any():
                continue
            yy, xx = np.nonzero(sel)
            pix = (yy + sl[0].start) * W + (xx + sl[1].start)
            p_cam = np.take(raysf, pix, axis=0) * zf[pix][:, None]
            pl = scene.placed[k]
            face = r.face[sel]
            alb = model_color_at(pl.asset.model, face, r.bary[sel].astype(np.float64))
            view = np.take(viewf, pix, axis=0).astype(np.float32)
            nrm = r.normal[sel].astype(np.float32)
            nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm)), np.float32(1e-12))[:, None]
            ndv = np.einsum("ij,ij->i", nrm, view)
            nrm[ndv < 0] *= -1  # face the camera (open meshes, back faces)
            lit_k = [None if sm is None else sm.lit(p_cam, nrm) for sm in smaps]
            g = pl.asset.gloss
            col = shade_pixels(alb, nrm, view, lights, ks=0.05 + 0.25 * g, shininess=10 + 50 * g, lit=lit_k)
            for c in range(3):
                rgbp[c, pix] = col[:, c]
            cosf[pix] = np.abs(ndv)

    def _background(self, scene: Scene, fr: _Frame, rgbp: np.ndarray, rng: np.random.Generator) -> None:
        """Fill the pixels that hit nothing with the scene's vertical gradient times per-pixel noise."""
        W, H = self.W, self.H
        bg = np.flatnonzero(fr.owner.ravel() == _BACKGROUND)
        if len(bg):
            top, bottom, lvl = scene.bg
            a = (bg // W).astype(np.float32) / np.float32(max(H - 1, 1))
            shade = 1 + np.float32(lvl) * rng.standard_normal(len(bg), dtype=np.float32)
            for c in range(3):
                rgbp[c, bg] = (np.float32(top[c]) * (1 - a) + np.float32(bottom[c]) * a) * shade

    def _annotate(self, scene: Scene, R_wc: np.ndarray, t_wc: np.ndarray, casts: list[_Cast | None],
                  sensor: np.ndarray):
        """BOP ground truth of every annotated item against the sensor depth ``sensor`` (H, W) mm:
        ``(scene_gt entries, scene_gt_info entries, [(mask, mask_visib)])``, in the order of ``scene.placed``."""
        W, H = self.W, self.H
        gts, infos, masks = [], [], []
        for k, pl in enumerate(scene.placed):
            if not pl.gt:
                continue
            r = casts[k]
            if r is None:  # whole sphere outside the padded canvas: still annotated, as BOP does
                r = _Cast(R=R_wc @ pl.R, t=R_wc @ pl.t + t_wc, bbox_obj=[-1, -1, -1, -1])
            gts.append(gt_to_json(pl.asset.obj_id, r.R, r.t))
            mask = np.zeros((H, W), dtype=bool)
            visib = np.zeros((H, W), dtype=bool)
            if r.sl is not None:
                sl, d_in = r.sl, r.d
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
                "bbox_obj": r.bbox_obj if r.bbox_obj is not None else [-1, -1, -1, -1],
                "bbox_visib": _bbox(vx, vy),
                "px_count_all": n_all,
                "px_count_valid": n_valid,
                "px_count_visib": n_vis,
                "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
            })
            masks.append((mask, visib))
        return gts, infos, masks
