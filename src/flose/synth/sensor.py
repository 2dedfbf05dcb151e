"""The camera's sensor model: how rendered radiance and depth become the stored RGB and depth images.

RGB: a slight optical blur, a random white balance and exposure, Gaussian noise, 8-bit quantisation. Depth:
Gaussian noise ``sigma = depth_noise_mm + depth_noise_per_m * z / 1000``; no depth (0) in random elliptic blobs
(half of them on annotated objects), at grazing angles, on the far side of depth discontinuities, at a few random
pixels and beyond ``max_depth_mm``; quantised to ``uint16`` with ``depth_scale`` (depth_mm = png * depth_scale).
The draws from ``rng`` come in a fixed order, so an image's noise follows from its seed.
"""

from __future__ import annotations

import math

import numpy as np

from flose.synth.config import SynthConfig

__all__ = ["camera_rgb", "sensor_depth"]


def camera_rgb(cfg: SynthConfig, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Linear radiance (H, W, 3) float32 -> uint8: slight optical blur (0.6 sharp + 0.4 of a
    [1 2 1]^2 / 16 filter), a random white balance and exposure, Gaussian noise."""
    p = np.pad(rgb, ((1, 1), (1, 1), (0, 0)), mode="edge")
    h = p[:, 1:-1] * np.float32(2)
    h += p[:, :-2]
    h += p[:, 2:]
    bl = h[1:-1] * np.float32(2)
    bl += h[:-2]
    bl += h[2:]
    gain = (rng.uniform(0.9, 1.1, size=3) * rng.uniform(0.85, 1.15) * 255.0).astype(np.float32)
    out = rgb * np.float32(0.6)
    out += bl * np.float32(0.4 / 16)
    out *= gain
    if cfg.rgb_noise > 0:
        out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(cfg.rgb_noise)
    np.rint(out, out=out)
    np.clip(out, 0, 255, out=out)
    return out.astype(np.uint8)


def sensor_depth(cfg: SynthConfig, clean: np.ndarray, cosv: np.ndarray, owner: np.ndarray, gt_codes: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """Noisy, incomplete uint16 depth. Independent per-pixel dropouts (grazing angle, far side of
    depth jumps, random pixels) are drawn with one uniform field: P(drop) = 1 - prod(1 - p_i).

    clean: (H, W) rendered z in mm (0: nothing); cosv: (H, W) |cos(normal, ray)|; owner: (H, W) int8 index of
    the item seen at each pixel, and ``gt_codes`` the indices of the annotated items (every other blob is centred
    on one of their pixels). Returns depth in ``cfg.depth_scale`` units, 0 where the sensor has none."""
    W, H = int(cfg.width), int(cfg.height)
    valid = (clean > 0) & (clean <= cfg.max_depth_mm)
    keep = np.ones((H, W), dtype=np.float32)  # prod(1 - p_i)
    if cfg.grazing_cos > 0 and cfg.grazing_dropout > 0:
        keep -= np.clip(1.0 - cosv / np.float32(cfg.grazing_cos), 0.0, 1.0) * np.float32(cfg.grazing_dropout)
    if cfg.edge_dropout > 0:
        z = np.where(valid, clean, 1e9)
        edge = np.zeros((H, W), dtype=bool)
        dx = z[:, 1:] - z[:, :-1]
        jx = np.abs(dx) > cfg.edge_jump_mm
        edge[:, :-1] |= jx & (dx < 0)  # the left pixel is the far one
        edge[:, 1:] |= jx & (dx > 0)
        dy = z[1:] - z[:-1]
        jy = np.abs(dy) > cfg.edge_jump_mm
        edge[:-1] |= jy & (dy < 0)
        edge[1:] |= jy & (dy > 0)
        keep[edge] *= np.float32(1.0 - cfg.edge_dropout)
    if cfg.missing_fraction > 0:
        keep *= np.float32(1.0 - cfg.missing_fraction)
    drop = ~valid | (rng.random((H, W), dtype=np.float32) >= keep)
    # elliptic blobs, every other one centred on an annotated object's pixel
    nb = int(rng.integers(cfg.missing_blobs[0], cfg.missing_blobs[1] + 1))
    obj_pix = np.flatnonzero(np.isin(owner.ravel(), gt_codes)) if nb else np.zeros(0, dtype=np.int64)
    scale = math.sqrt(W * H / (640.0 * 480.0))
    for i in range(nb):
        if i % 2 == 0 and len(obj_pix):
            cy, cx = divmod(int(obj_pix[int(rng.integers(len(obj_pix)))]), W)
        else:
            cx, cy = int(rng.integers(W)), int(rng.integers(H))
        ra = rng.uniform(*cfg.blob_radius_px) * scale
        rb = ra * rng.uniform(0.4, 1.0)
        th = rng.uniform(0, np.pi)
        m = int(math.ceil(ra)) + 1
        y0, y1, x0, x1 = max(cy - m, 0), min(cy + m + 1, H), max(cx - m, 0), min(cx + m + 1, W)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        u = (xx - cx) * math.cos(th) + (yy - cy) * math.sin(th)
        v = -(xx - cx) * math.sin(th) + (yy - cy) * math.cos(th)
        drop[y0:y1, x0:x1] |= (u / ra) ** 2 + (v / rb) ** 2 <= 1.0
    sigma = cfg.depth_noise_mm + (cfg.depth_noise_per_m / 1000.0) * clean
    q = np.rint((clean + rng.standard_normal((H, W), dtype=np.float32) * sigma) / cfg.depth_scale)
    drop |= (q < 1) | (q > 65535)
    q[drop] = 0
    return q.astype(np.uint16)
