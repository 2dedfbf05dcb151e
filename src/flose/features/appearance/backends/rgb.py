"""``rgb``: a trivial colour baseline backend (needs nothing but torch).

Per pixel, at blur scales sigma = 0, 2, 6 px (of the ``input_size`` working image): RGB - 0.5 and HSV
as (S cos H, S sin H, V - 0.5) (hue on the circle, so red does not wrap); plus the local RGB
standard deviation at sigma = 4 px.  G = 3 x 6 + 3 = 21, stride 1, offset 0.  Centred values make
cosine similarity meaningful.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from flose.features.appearance.backend import BaseBackend

SIGMAS = (0.0, 2.0, 6.0)
STD_SIGMA = 4.0


def _gauss_blur(x, sigma: float):
    if sigma <= 0:
        return x
    r = int(math.ceil(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=x.dtype) / sigma) ** 2)
    k = k / k.sum()
    C = x.shape[1]
    pad_mode = "reflect" if min(x.shape[-2:]) > r else "replicate"
    y = F.pad(x, (r, r, 0, 0), mode=pad_mode)
    y = F.conv2d(y, k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    y = F.pad(y, (0, 0, r, r), mode=pad_mode)
    return F.conv2d(y, k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)


def _hsv_feats(rgb):
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    mx, _ = rgb.max(1)
    mn, _ = rgb.min(1)
    delta = mx - mn
    sat = torch.where(mx > 1e-6, delta / mx.clamp_min(1e-6), torch.zeros_like(mx))
    dd = delta.clamp_min(1e-6)
    h = torch.where(mx == r, ((g - b) / dd) % 6, torch.where(mx == g, (b - r) / dd + 2, (r - g) / dd + 4))
    h = h * (math.pi / 3)
    h = torch.where(delta > 1e-6, h, torch.zeros_like(h))
    return torch.stack([sat * torch.cos(h), sat * torch.sin(h), mx - 0.5], 1)


class RGBBackend(BaseBackend):
    """Colour statistics at a few blur scales; ``input_size`` (default 224) is the working resolution."""

    name = "rgb"
    stride = 1.0
    offset = 0.0
    size_multiple = 1

    def __init__(self, arg: str | None = None, input_size: int = 224, batch_size: int = 8):
        if arg:
            raise ValueError("the rgb backend takes no argument")
        self.input_size = int(input_size)
        self.batch_size = int(batch_size)
        self.dim = 6 * len(SIGMAS) + 3

    def _fingerprint(self) -> str:
        return f"s{SIGMAS}-std{STD_SIGMA}"

    def _forward(self, x) -> np.ndarray:
        with torch.no_grad():
            parts = []
            for s in SIGMAS:
                xb = _gauss_blur(x, s)
                parts += [xb - 0.5, _hsv_feats(xb)]
            m = _gauss_blur(x, STD_SIGMA)
            var = (_gauss_blur(x * x, STD_SIGMA) - m * m).clamp_min(0)
            parts.append(var.sqrt())
            return torch.cat(parts, 1).numpy()
