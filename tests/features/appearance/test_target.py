"""Target side: crop geometry, the background of the crop, several crops per backend call."""

import numpy as np
import pytest

from flose.features.appearance.registry import make_backend
from flose.features.appearance.target import crop_box, crop_image, image_to_crop, target_features, target_features_batch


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


@pytest.mark.parametrize("spec,tol", [("rgb", 1e-6), ("xfeat", 1e-4)])
def test_batched_crops_give_the_features_of_one_crop_per_call(spec, tol):
    """target_features_batch (all objects of an image in one backend call, batch_size crops per forward pass)
    equals target_features called once per object, to float32 rounding."""
    kw = {"input_size": 64} if spec == "rgb" else {"input_size": 128}
    b = make_backend(spec, **kw)
    rng = np.random.default_rng(0)
    H, W = 90, 120
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    vv, uu = np.mgrid[0:H, 0:W]
    masks = [((uu - cx) ** 2 + (vv - cy) ** 2 < r ** 2) for cx, cy, r in
             ((30, 30, 12), (90, 60, 20), (60, 45, 30), (5, 85, 10), (110, 10, 15), (60, 20, 8), (20, 60, 14),
              (80, 25, 9), (100, 80, 11), (45, 70, 16))]  # 10 crops: more than one forward pass of batch_size 8
    pix = [np.stack(np.nonzero(m)[::-1], 1) for m in masks]
    batched = target_features_batch(b, rgb, masks, pix)
    for m, p, f in zip(masks, pix, batched):
        one = target_features(b, rgb, m, p)
        assert f.shape == one.shape == (len(p), b.dim)
        np.testing.assert_allclose(f, one, atol=tol, rtol=0)
    assert target_features_batch(b, rgb, [], []) == []
