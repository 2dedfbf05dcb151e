"""Target-side appearance features: the backend run on a square crop centred on the object's mask.

The crop is centred on the mask barycentre (:func:`crop_box`), cut out with zero padding where it
leaves the image and resized to ``backend.input_size`` (:func:`crop_image`); every point of the target
``T`` then takes the bilinear feature at its pixel, mapped into the crop by :func:`image_to_crop`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image

from flose.errors import FloseInputError
from flose.features.appearance.backend import AppearanceBackend
from flose.features.appearance.registry import make_backend

__all__ = ["CropBox", "crop_box", "crop_image", "image_to_crop", "target_features", "target_features_batch"]


@dataclass(frozen=True)
class CropBox:
    """Square window of the full image: pixels ``x0 .. x0+side-1`` by ``y0 .. y0+side-1`` (may leave the
    image: padded with zeros), resized to ``size`` x ``size``.  ``center`` = mask barycentre (u, v)."""

    x0: int
    y0: int
    side: int
    size: int
    center: tuple[float, float]


def crop_box(mask: np.ndarray, size: int, margin: float = 1.2) -> CropBox:
    """Square crop around a mask: centred on its barycentre, side = ``margin`` x the larger bbox extent,
    enlarged if needed so that the whole bbox fits (the barycentre is rarely the bbox centre)."""
    v, u = np.nonzero(np.asarray(mask, dtype=bool))
    if len(u) == 0:
        raise FloseInputError(None, "empty object mask", "the detection/segmentation gave no pixel for this object",
                              field="mask")
    cu, cv = float(u.mean()), float(v.mean())
    extent = max(u.max() - u.min() + 1, v.max() - v.min() + 1)
    need = 2.0 * max(cu - u.min(), u.max() - cu, cv - v.min(), v.max() - cv) + 1.0
    side = int(math.ceil(max(margin * extent, need, 2.0)))
    x0 = int(round(cu - (side - 1) / 2.0))
    y0 = int(round(cv - (side - 1) / 2.0))
    return CropBox(x0=x0, y0=y0, side=side, size=int(size), center=(cu, cv))


def crop_image(rgb: np.ndarray, box: CropBox) -> np.ndarray:
    """Cut ``box`` out of ``rgb`` (zero padding outside the image) and resize it to (size, size, 3) uint8
    (bilinear, antialiased when shrinking, pixel-centre aligned)."""
    H, W = rgb.shape[:2]
    win = np.zeros((box.side, box.side, 3), dtype=np.uint8)
    xa, ya = max(box.x0, 0), max(box.y0, 0)
    xb, yb = min(box.x0 + box.side, W), min(box.y0 + box.side, H)
    if xa < xb and ya < yb:
        win[ya - box.y0:yb - box.y0, xa - box.x0:xb - box.x0] = rgb[ya:yb, xa:xb, :3]
    if box.side == box.size:
        return win
    return np.asarray(Image.fromarray(win).resize((box.size, box.size), Image.BILINEAR))


def image_to_crop(pixels_uv: np.ndarray, box: CropBox) -> np.ndarray:
    """Full-image pixels (M, 2) -> pixel coordinates in the resized crop (pixel centres on integers)."""
    uv = np.asarray(pixels_uv, dtype=np.float64).reshape(-1, 2)
    s = box.size / box.side
    return np.stack([(uv[:, 0] - box.x0 + 0.5) * s - 0.5, (uv[:, 1] - box.y0 + 0.5) * s - 0.5], axis=1)


def target_features(backend: AppearanceBackend | str, rgb: np.ndarray, mask: np.ndarray, pixels_uv: np.ndarray,
                    margin: float = 1.2, background: str = "black") -> np.ndarray:
    """Appearance features of target points: (M, 2) pixels ``(u, v)`` of the points of T -> (M, G) float32.

    The backend runs on a square crop centred on the mask barycentre (:func:`crop_box`), resized to
    ``backend.input_size``.  ``background="black"`` (default) zeroes the pixels outside ``mask`` first,
    like the black background of the query renderings, so both sides see the object on the same
    background; ``"keep"`` leaves the scene around the object, as the paper's wording ("a regular crop
    of I") suggests.  How the two compare: ``docs/notes/appearance.md``.
    """
    return target_features_batch(backend, rgb, [mask], [pixels_uv], margin, background)[0]


def target_features_batch(backend: AppearanceBackend | str, rgb: np.ndarray, masks: list[np.ndarray],
                          pixels_uv: list[np.ndarray], margin: float = 1.2, background: str = "black") -> list[np.ndarray]:
    """:func:`target_features` of several objects of one image, their crops in one ``backend.dense`` call
    (batched by the backend, ``batch_size`` crops per forward pass): masks[i] (H, W) bool and pixels_uv[i]
    (M_i, 2) -> a list of (M_i, G) float32, the same features as one call per object (the backends treat the
    images of a batch independently; equal to float32 rounding, ``tests/features/test_target_batch.py``)."""
    backend = make_backend(backend)
    if len(masks) != len(pixels_uv):
        raise ValueError(f"{len(masks)} masks but {len(pixels_uv)} pixel arrays")
    if not masks:
        return []
    img = np.asarray(rgb)[..., :3]
    if background not in ("keep", "black"):
        raise ValueError("background must be 'keep' or 'black'")
    crops, boxes = [], []
    for mask in masks:
        mask = np.asarray(mask, dtype=bool)
        im = np.where(mask[..., None], img, 0).astype(np.uint8) if background == "black" else img
        box = crop_box(mask, backend.input_size, margin)
        crops.append(crop_image(im, box))
        boxes.append(box)
    feats = backend.dense(np.stack(crops))
    return [backend.sample(feats, image_to_crop(px, box), i) for i, (px, box) in enumerate(zip(pixels_uv, boxes))]
