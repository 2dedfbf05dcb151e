"""Visual output: pose overlays (the paper's qualitative figure style) and plots."""

from __future__ import annotations

import numpy as np

from flose.geometry.render import Light, Renderer

PALETTE = np.array([[230, 25, 75], [60, 180, 75], [0, 130, 200], [245, 130, 48], [145, 30, 180],
                    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 190], [0, 128, 128]], dtype=np.uint8)


def grey_background(rgb: np.ndarray | None, depth: np.ndarray | None, shape) -> np.ndarray:
    """(H,W,3) uint8 grey version of the image (or of the depth map when there is no RGB)."""
    if rgb is not None:
        g = (rgb[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32))
    elif depth is not None:
        v = depth[depth > 0]
        lo, hi = (np.percentile(v, 2), np.percentile(v, 98)) if v.size else (0, 1)
        g = np.where(depth > 0, 255 * (1 - np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)), 0)
    else:
        g = np.zeros(shape, dtype=np.float32)
    g = 0.6 * g + 40
    return np.repeat(np.clip(g, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def overlay_poses(rgb, depth, K, poses, renderer: Renderer, alpha: float = 0.75, contour: bool = True,
                  labels: bool = True):
    """Draw posed models over the grey image.

    poses: list of ``(obj_id, R (3,3), t (3,) mm, colour (3,) uint8 or None[, label str])``. Models are rendered
    with their own colours (vertex colours/texture) and shading, blended with ``alpha``, and outlined in the given
    (or a palette) colour; with ``labels``, each pose's label (default: ``obj <id>``) is written at the top-left
    of its silhouette in the outline colour. Returns (H,W,3) uint8.
    """
    H, W = (rgb.shape[:2] if rgb is not None else depth.shape)
    img = grey_background(rgb, depth, (H, W)).astype(np.float32)
    objs = [(p[0], p[1], p[2]) for p in poses]
    if not objs:
        return img.astype(np.uint8)
    out = renderer.render(K, W, H, objs, shade=True, lights=[Light(direction=np.array([0.0, 0.3, 1.0]), intensity=0.7, ambient=0.45)])
    hit = out.inst >= 0
    img[hit] = (1 - alpha) * img[hit] + alpha * out.rgb[hit].astype(np.float32)
    texts = []
    for k, p in enumerate(poses):
        m = out.inst == k
        if not m.any():
            continue
        col = p[3]
        c = PALETTE[k % len(PALETTE)] if col is None else np.asarray(col, dtype=np.uint8)
        if contour:
            img[_dilate(m & ~(_erode(m)))] = c
        if labels:
            ys, xs = np.nonzero(m)
            texts.append(((int(xs.min()), max(0, int(ys.min()) - 12)), p[4] if len(p) > 4 else f"obj {p[0]}", c))
    img = np.clip(img, 0, 255).astype(np.uint8)
    return _draw_labels(img, texts) if texts else img


def _draw_labels(img: np.ndarray, texts) -> np.ndarray:
    """Text on a dark box at each ``((x, y), text, colour)``, with PIL's built-in bitmap font."""
    from PIL import Image, ImageDraw  # only for text

    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    for (x, y), text, c in texts:
        box = draw.textbbox((x, y), text)
        draw.rectangle((box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1), fill=(0, 0, 0))
        draw.text((x, y), text, fill=tuple(int(v) for v in c))
    return np.asarray(im)


def caption(img: np.ndarray, text: str) -> np.ndarray:
    """The image with a one-line caption bar on top (e.g. "ground truth" / "estimate")."""
    from PIL import Image, ImageDraw  # only for text

    bar = Image.new("RGB", (img.shape[1], 16), (0, 0, 0))
    ImageDraw.Draw(bar).text((4, 2), text, fill=(255, 255, 255))
    return np.concatenate([np.asarray(bar), img], axis=0)


def _erode(m):
    e = m.copy()
    e[1:] &= m[:-1]
    e[:-1] &= m[1:]
    e[:, 1:] &= m[:, :-1]
    e[:, :-1] &= m[:, 1:]
    return e


def _dilate(m):
    d = m.copy()
    d[1:] |= m[:-1]
    d[:-1] |= m[1:]
    d[:, 1:] |= m[:, :-1]
    d[:, :-1] |= m[:, 1:]
    return d


def side_by_side(*imgs: np.ndarray) -> np.ndarray:
    h = max(i.shape[0] for i in imgs)
    pads = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0))) for i in imgs]
    return np.concatenate(pads, axis=1)
