"""Bilinear sampling of dense feature maps and the pixel / patch-centre convention."""

import numpy as np

from flose.features.appearance.dense import DenseFeatures, sample_features
from tests.helpers.appearance_objects import PatchMean


def test_bilinear_sampling_linear_ramp_exact():
    h, w = 5, 7
    ii, jj = np.mgrid[0:h, 0:w].astype(np.float32)
    maps = np.stack([jj, ii, 2 * jj - 3 * ii + 1])[None]  # (1, 3, h, w): linear in the cell coordinates
    f = DenseFeatures(maps=maps, image_size=(h * 14, w * 14), net_size=(h * 14, w * 14), stride=14.0, offset=6.5)
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(6.5, 14 * (w - 1) + 6.5, 200), rng.uniform(6.5, 14 * (h - 1) + 6.5, 200)], 1)
    x, y = (uv[:, 0] - 6.5) / 14, (uv[:, 1] - 6.5) / 14
    np.testing.assert_allclose(sample_features(f, uv), np.stack([x, y, 2 * x - 3 * y + 1], 1), atol=1e-4)
    # patch centres give the cell values exactly; beyond the outer centres the border value is kept
    np.testing.assert_allclose(sample_features(f, [[14 * 3 + 6.5, 14 * 2 + 6.5]])[0], [3, 2, 1])
    np.testing.assert_allclose(sample_features(f, [[0, 0], [w * 14 - 1, h * 14 - 1]]), [[0, 0, 1], [w - 1, h - 1, 2 * (w - 1) - 3 * (h - 1) + 1]])
    # an image twice the working size: pixel u sits at u' = (u + 0.5) / 2 - 0.5
    f2 = DenseFeatures(maps=maps, image_size=(h * 28, w * 28), net_size=(h * 14, w * 14), stride=14.0, offset=6.5)
    u_img = (14 * 4 + 6.5 + 0.5) * 2 - 0.5
    np.testing.assert_allclose(sample_features(f2, [[u_img, 20.0 * 2 + 0.5]])[0, 0], 4.0, atol=1e-6)


def test_patch_centre_convention_end_to_end():
    # Image intensity = u (a ramp).  The mean of each 14-px patch is the u of its centre, so if the
    # cell centre is placed right (offset 6.5) sampling at pixel u returns u, also through a resize.
    for W, size in ((112, 112), (224, 112)):
        img = np.repeat(np.repeat(np.arange(W, dtype=np.uint8)[None, :, None], 3, 2), 56 * W // size, 0)[None]
        b = PatchMean(input_size=size)
        f = b.dense(img)
        assert f.maps.shape == (1, 1, 4, 8)
        u = np.linspace(14.0 * W / size, W - 14.0 * W / size - 1, 50)
        got = b.sample(f, np.stack([u, np.full_like(u, 10.0)], 1))[:, 0]
        np.testing.assert_allclose(got, u, atol=0.05)
