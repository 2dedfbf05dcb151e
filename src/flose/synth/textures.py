"""Procedural colour for the synthetic scenes: HSV conversion, mip-mapped textures of the planes.

Everything here draws from the caller's generator only, in a fixed order, so a scene's textures follow from its
seed.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PlaneTexture", "hsv_to_rgb"]


def hsv_to_rgb(h, s, v) -> np.ndarray:
    """HSV -> RGB in [0, 1], vectorised: h, s, v broadcast to a shape S, the result is (*S, 3) float64.

    The hue wraps (``h % 1``). This is ``colorsys.hsv_to_rgb`` operation for operation (same products, same
    order), so a scalar call gives exactly colorsys's numbers; the generated datasets depend on that.
    """
    h, s, v = np.broadcast_arrays(np.asarray(h, float) % 1.0, np.asarray(s, float), np.asarray(v, float))
    i = np.floor(h * 6.0).astype(int) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    rgb = np.zeros(h.shape + (3,))
    for k, (r, g, b) in enumerate(table):
        m = i == k
        rgb[m] = np.stack([r[m], g[m], b[m]], axis=1)
    return rgb


class PlaneTexture:
    """Procedural albedo of a horizontal plane, baked once per scene into an (n, n, 3) float32 map
    of ``tile_mm / n`` mm texels that tiles the plane seamlessly (every pattern is periodic in the
    tile); looked up per pixel by nearest texel, one gather per pixel.

    Patterns: smooth two-octave value noise, checker tiles, or wood-like wavy stripes.
    """

    def __init__(self, rng: np.random.Generator, tile_mm: float, n: int, dark: bool = False):
        kind = int(rng.integers(3))  # 0 noise, 1 checker, 2 stripes
        v = rng.uniform(0.25, 0.6) if dark else rng.uniform(0.35, 0.9)
        c1 = hsv_to_rgb(rng.random(), rng.uniform(0.05, 0.6), v)
        if rng.random() < 0.5:
            c2 = c1 * rng.uniform(0.45, 0.85)
        else:
            c2 = hsv_to_rgb(rng.random(), rng.uniform(0.05, 0.6), rng.uniform(0.25, 0.9))
        self.tile, self.n = float(tile_mm), int(n)
        if self.n & (self.n - 1):
            raise ValueError("texture size must be a power of two")
        self.texel = self.tile / self.n
        c = (np.arange(self.n) + 0.5) / self.n  # texel centres in tile units [0, 1)
        X, Y = c[:, None], c[None, :]
        mix = rng.uniform(0.15, 0.45)
        noise = ((1 - mix) * self._noise(rng, c, self.tile / rng.uniform(80.0, 300.0))
                 + mix * self._noise(rng, c, self.tile / rng.uniform(6.0, 25.0)))
        if kind == 0:
            t = noise
        elif kind == 1:
            cells = 2 * max(1, int(round(self.tile / rng.uniform(30.0, 120.0) / 2)))
            t = 0.8 * ((np.floor(X * cells) + np.floor(Y * cells)) % 2) + 0.2 * noise
        else:
            k = self.tile / rng.uniform(8.0, 40.0)
            th = rng.uniform(0, np.pi)
            k1, k2 = int(round(k * math.cos(th))), int(round(k * math.sin(th)))
            t = 0.5 + 0.5 * np.sin(2 * np.pi * (k1 * X + k2 * Y + 3.0 * noise))
            t = 0.75 * t + 0.25 * noise
        img = (c1[None, None] + (c2 - c1)[None, None] * t[..., None]).astype(np.float32)
        # mip pyramid (2x2 box averages), concatenated: level l has n >> l texels per side
        levels, self.offsets, off = [], [], 0
        while True:
            levels.append(img.reshape(-1, 3))
            self.offsets.append(off)
            off += img.shape[0] * img.shape[1]
            if img.shape[0] <= 8:
                break
            img = 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])
        self.map = np.concatenate(levels, axis=0)
        self.offsets = np.array(self.offsets, dtype=np.int64)

    @staticmethod
    def _noise(rng, c: np.ndarray, cells_per_tile: float) -> np.ndarray:
        """Periodic value noise on the (n, n) texel grid with texel centres ``c`` (tile units):
        smoothstep-bilinear over a random (G, G) lattice, interpolated separably (rows, then columns)."""
        G = max(2, int(round(cells_per_tile)))
        grid = rng.random((G, G)).astype(np.float32)
        u = c * G
        i0 = np.floor(u)
        f = (u - i0).astype(np.float32)
        f = f * f * (3 - 2 * f)
        i0 = i0.astype(np.int64) % G
        i1 = (i0 + 1) % G
        A = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]  # (n, G): along x
        return A[:, i0] * (1 - f)[None] + A[:, i1] * f[None]  # (n, n): along y

    def lookup(self, x: np.ndarray, y: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Albedo (N, 3) float32 in [0, 1] at world (x, y) mm, from the mip level whose texels are
        about ``footprint`` (N,) mm (a pixel's size on the plane): no aliasing far away."""
        lvl = np.clip(np.rint(np.log2(np.maximum(footprint, np.float32(1e-6)) * np.float32(1.0 / self.texel))),
                      0, len(self.offsets) - 1).astype(np.int32)
        n = np.int32(self.n) >> lvl  # powers of two: "% n" is "& (n - 1)", also for negative i
        inv = np.float32(1.0 / self.texel) / (np.int32(1) << lvl).astype(np.float32)
        i = np.floor(x * inv).astype(np.int32) & (n - 1)
        j = np.floor(y * inv).astype(np.int32) & (n - 1)
        return np.take(self.map, self.offsets[lvl] + (i * n + j), axis=0)
