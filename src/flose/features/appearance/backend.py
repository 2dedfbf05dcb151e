"""The appearance-backend interface: what a frozen dense image-feature extractor must provide.

:class:`AppearanceBackend` is the protocol the target and query sides call; :class:`BaseBackend` is the
shared implementation the built-in backends (:mod:`flose.features.appearance.backends`) subclass.  A
backend maps uint8 RGB images to :class:`~flose.features.appearance.dense.DenseFeatures` and samples
them at pixels following the pixel / feature-cell convention of :mod:`flose.features.appearance.dense`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F

from flose.features.appearance.dense import DenseFeatures, sample_features

__all__ = ["AppearanceBackend", "BaseBackend"]


@runtime_checkable
class AppearanceBackend(Protocol):
    """A frozen dense image-feature extractor.

    name: registry name.  dim: G.  input_size: side (px) of the square crops / renderings it is fed.
    cache_key: identity for on-disk caches (name, settings and a fingerprint of the weights).
    """

    name: str
    dim: int
    input_size: int
    cache_key: str

    def dense(self, images: np.ndarray) -> DenseFeatures:
        """uint8 (B, H, W, 3) RGB (or one (H, W, 3)) -> :class:`DenseFeatures` (maps (B, G, h, w))."""
        ...

    def sample(self, feats: DenseFeatures, pixels_uv: np.ndarray, index: int = 0) -> np.ndarray:
        """(M, 2) pixels ``(u, v)`` of the image given to ``dense`` -> (M, G) float32 (bilinear)."""
        ...


class BaseBackend:
    """Shared machinery: resize to the working size, batching, sampling.

    Subclasses set ``name, dim, input_size, stride, offset, size_multiple`` and implement
    ``_forward(x)``: float32 torch tensor (B, 3, H', W') RGB in [0, 1] -> (B, G, h, w) float32 numpy.
    """

    name: str = "base"
    dim: int = 0
    input_size: int = 224
    stride: float = 1.0
    offset: float = 0.0
    size_multiple: int = 1
    batch_size: int = 8

    @property
    def cache_key(self) -> str:
        return f"{self.name}|in{self.input_size}|{self._fingerprint()}"

    def _fingerprint(self) -> str:
        return ""

    def net_size(self, H: int, W: int) -> tuple[int, int]:
        """Working size for an (H, W) input: longer side -> ``input_size``, both sides multiples of
        ``size_multiple`` (a square input gives ``(input_size, input_size)``)."""
        m = self.size_multiple
        s = self.input_size / max(H, W)
        return (max(m, int(round(H * s / m)) * m), max(m, int(round(W * s / m)) * m))

    def _forward(self, x):  # pragma: no cover - abstract
        raise NotImplementedError

    def dense(self, images: np.ndarray) -> DenseFeatures:
        images = np.asarray(images)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
            raise ValueError(f"images must be (B, H, W, 3) uint8 RGB, got {images.shape} {images.dtype}")
        B, H, W, _ = images.shape
        Hn, Wn = self.net_size(H, W)
        outs = []
        for s in range(0, B, self.batch_size):
            x = torch.from_numpy(np.array(images[s:s + self.batch_size], dtype=np.uint8, order="C")).permute(0, 3, 1, 2).float() / 255.0
            if (Hn, Wn) != (H, W):
                x = F.interpolate(x, size=(Hn, Wn), mode="bilinear", align_corners=False, antialias=Hn < H or Wn < W)
            outs.append(np.asarray(self._forward(x), dtype=np.float32))
        maps = np.concatenate(outs, axis=0)
        return DenseFeatures(maps=maps, image_size=(H, W), net_size=(Hn, Wn), stride=float(self.stride),
                             offset=float(self.offset))

    def sample(self, feats: DenseFeatures, pixels_uv: np.ndarray, index: int = 0) -> np.ndarray:
        return sample_features(feats, pixels_uv, index)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name} G={self.dim} input={self.input_size}>"
