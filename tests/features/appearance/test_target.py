"""Target side: crop geometry and the background of the crop."""

import numpy as np
import pytest

from flose.features.appearance.registry import make_backend
from flose.features.appearance.target import crop_box, crop_image, image_to_crop, target_features


def test_crop_geometry():
    H, W = 120, 160
    vv, uu = np.mgrid[0:H, 0:W]
    mask = ((uu - 140) ** 2 + (vv - 30) ** 2 < 25 ** 2) | ((uu >= 120) & (uu < 158) & (vv >= 30) & (vv < 40))
    box = crop_box(mask, size=64, margin=1.3)
    v, u = np.nonzero(mask)
    cu, cv = u.mean(), v.mean()
    assert box.center == pytest.approx((cu, cv))
    # centred on the barycentre (to half a pixel), larger than margin x extent, holds the whole bbox
    assert abs(box.x0 + (box.side - 1) / 2 - cu) <= 0.5 and abs(box.y0 + (box.side - 1) / 2 - cv) <= 0.5
    assert box.side >= 1.3 * max(np.ptp(u) + 1, np.ptp(v) + 1)
    c = image_to_crop(np.stack([u, v], 1), box)
    assert c.min() >= -0.5 and c.max() <= box.size - 0.5
    np.testing.assert_allclose(image_to_crop([[cu, cv]], box)[0], [(box.size - 1) / 2] * 2, atol=0.5 * box.size / box.side + 1e-9)
    # the crop leaves the image (object at the border): padded with zeros, content where the mapping says
    assert box.x0 + box.side > W or box.y0 < 0
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = 200
    rgb[mask] = (0, 255, 0)
    crop = crop_image(rgb, box)
    assert crop.shape == (64, 64, 3)
    assert (crop[-1, -1] == 0).all() or (crop[0, 0] == 0).all()  # padding
    cc = np.round(image_to_crop([[140, 30]], box)[0]).astype(int)  # inside the disc
    assert tuple(crop[cc[1], cc[0]]) == (0, 255, 0)
    cc = np.round(image_to_crop([[100, 80]], box)[0]).astype(int)
    if 0 <= cc[0] < 64 and 0 <= cc[1] < 64:
        assert crop[cc[1], cc[0], 0] > 150  # background red where the image is red


def test_target_features_black_background():
    b = make_backend("rgb", input_size=48)
    rgb = np.full((60, 80, 3), 255, np.uint8)
    mask = np.zeros((60, 80), bool)
    mask[20:40, 30:50] = True
    rgb[mask] = (255, 0, 0)
    uv = np.array([[40, 30]])
    keep = target_features(b, rgb, mask, uv, background="keep")
    black = target_features(b, rgb, mask, uv)  # default: black outside the mask
    np.testing.assert_allclose(keep[0, :3], [0.5, -0.5, -0.5], atol=1e-6)
    # the blurred channels see white around the square when it is kept, black when masked out
    assert keep[0, 12] > black[0, 12]
