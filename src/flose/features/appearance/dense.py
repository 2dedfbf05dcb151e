"""Bilinear sampling of a backend's dense feature maps at image pixels.

Pixel / feature-cell convention
-------------------------------
Pixels follow :mod:`flose.conventions`: integer ``(u, v)`` are pixel *centres*.  A backend resizes
its input ``(H, W)`` to its working size ``(H', W')`` (pixel-centre aligned, like OpenCV /
``align_corners=False``), so image pixel ``u`` sits at ``u' = (u + 0.5) * W'/W - 0.5``.  Feature cell
``j`` of a map with stride ``s`` is centred on working-image pixel ``offset + s * j``:

* ViT with patch ``p`` (DINOv2: 14): patch ``j`` covers pixels ``p j .. p j + p - 1``, so
  ``offset = (p - 1) / 2`` = 6.5 and a pixel at a patch centre gets exactly that patch's token;
* XFeat (stride 8): ``offset = 1.0``, the centroid of the descriptor's input gradient (the conv chain
  alone would put it at 0, the avg-pool skip at 1.5; the measurement: ``docs/notes/appearance.md``);
* ``rgb`` (stride 1): ``offset = 0``.

:func:`sample_features` maps pixels to fractional cell coordinates ``x = (u' - offset) / s`` and
interpolates bilinearly between the 4 surrounding cell centres; points beyond the outermost centres
take the border value (clamped).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DenseFeatures", "bilinear_weights", "sample_features"]


@dataclass
class DenseFeatures:
    """Feature maps of a batch of images plus the map from image pixels to feature cells.

    maps: (B, G, h, w) float32.
    image_size: (H, W) of the images given to ``dense``.
    net_size: (H', W') the backend resized them to.
    stride: working-image pixels per feature cell.
    offset: working-image pixel coordinate of the centre of cell 0 (see the module docstring).
    """

    maps: np.ndarray
    image_size: tuple[int, int]
    net_size: tuple[int, int]
    stride: float
    offset: float

    def cell_coords(self, pixels_uv: np.ndarray) -> np.ndarray:
        """(M, 2) image pixels ``(u, v)`` -> (M, 2) fractional feature-cell coordinates ``(x, y)``."""
        uv = np.asarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
        H, W = self.image_size
        Hn, Wn = self.net_size
        u = (uv[:, 0] + 0.5) * (Wn / W) - 0.5
        v = (uv[:, 1] + 0.5) * (Hn / H) - 0.5
        return np.stack([(u - self.offset) / self.stride, (v - self.offset) / self.stride], axis=1)


def bilinear_weights(feats: DenseFeatures, pixels_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4 cells (flat indices ``y * w + x``, (M, 4) int64) and weights ((M, 4) float64, rows sum to 1)
    that :func:`sample_features` interpolates for each pixel."""
    h, w = feats.maps.shape[-2:]
    xy = feats.cell_coords(pixels_uv)
    x = np.clip(xy[:, 0], 0.0, w - 1)
    y = np.clip(xy[:, 1], 0.0, h - 1)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    idx = np.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], axis=1)
    wts = np.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], axis=1)
    return idx, wts


def sample_features(feats: DenseFeatures, pixels_uv: np.ndarray, index: int = 0, chunk: int = 16384) -> np.ndarray:
    """Bilinear feature at each pixel of image ``index``: (M, 2) ``(u, v)`` -> (M, G) float32.

    Cells are interpolated between their centres; outside the outermost centres the border value is
    used.  A linear ramp over cells is reproduced exactly.
    """
    G, h, w = feats.maps.shape[1:]
    flat = np.ascontiguousarray(feats.maps[index].reshape(G, h * w).T, dtype=np.float32)  # (h*w, G)
    uv = np.asarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
    out = np.empty((len(uv), G), dtype=np.float32)
    for s in range(0, len(uv), chunk):
        idx, wts = bilinear_weights(feats, uv[s:s + chunk])
        wts = wts.astype(np.float32)
        acc = flat[idx[:, 0]] * wts[:, 0:1]
        for k in range(1, 4):
            acc += flat[idx[:, k]] * wts[:, k:k + 1]
        out[s:s + chunk] = acc
    return out
