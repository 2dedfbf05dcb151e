"""Lighting of the synthetic views: directional lights, with shadow maps for the strongest.

Each image draws new lights: 1-3 directional lights and an ambient term (``SynthConfig.lights_per_image``); the
``shadow_lights`` strongest cast shadows through a shadow map, a depth map of the scene seen from a far pinhole
camera looking along the light. The table shadows the floor analytically (:func:`under_table`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flose.geometry.camera import sphere_bbox
from flose.geometry.render import Light, Renderer
from flose.geometry.rigid import look_at
from flose.synth.config import SynthConfig
from flose.synth.scene import Scene

__all__ = ["ShadowMap", "sample_lights", "shadow_maps", "under_table"]


def sample_lights(rng: np.random.Generator, cfg: SynthConfig, R_w2c: np.ndarray) -> list[Light]:
    """The lights of one view, directions in the camera frame (``R_w2c``: world -> camera): n directional lights
    from 25-85 deg above the table, intensities divided by sqrt(n) so more lights do not overexpose, and one
    ambient term shared by all."""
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


@dataclass
class ShadowMap:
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


def under_table(scene: Scene, x: np.ndarray, y: np.ndarray, d_w: np.ndarray) -> np.ndarray:
    """(N,) bool: floor points at world (x, y) whose ray towards the light (direction d_w, from
    the light) crosses the table rectangle, i.e. that lie in the table's shadow."""
    s_ = scene.floor_z / d_w[2]  # from z = floor_z up to z = 0 along -d_w (d_w[2] < 0)
    hx = x - s_ * d_w[0] - scene.table_c[0]
    hy = y - s_ * d_w[1] - scene.table_c[1]
    tr = scene.table_R
    return ((np.abs(tr[0, 0] * hx + tr[0, 1] * hy) <= scene.table_half[0])
            & (np.abs(tr[1, 0] * hx + tr[1, 1] * hy) <= scene.table_half[1]))



def shadow_maps(cfg: SynthConfig, renderer: Renderer, scene: Scene, lights: list[Light], R_wc: np.ndarray,
                t_wc: np.ndarray) -> list:
    """Per light: None, or a :class:`ShadowMap` for the ``shadow_lights`` strongest lights.
    Objects and distractors cast shadows: each is cast once, alone, in its window of a far
    light camera looking along the light direction."""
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
            dd = renderer.render_depth(pl.asset.key, R, t, K_l, S, S, window=win)
            sub = smap[win[1]:win[3], win[0]:win[2]]
            np.minimum(sub, np.where(dd > 0, dd, np.inf), out=sub)
        R_lc = R_lw @ R_wc.T  # camera -> light camera
        out[i] = ShadowMap(smap=smap, f=f, R_lc=R_lc, t_lc=t_lw - R_lc @ t_wc, to_light=-d_c, d_w=d_w,
                            texel=(D - reach) / f)
    return out
