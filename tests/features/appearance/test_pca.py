"""PCA of appearance features: fitted on the query features only, padding, save / load."""

import os
import stat

import numpy as np

from flose.features.appearance.pca import PCAProjector


def test_pca_fit_on_query_only():
    rng = np.random.default_rng(0)
    G, r = 100, 20
    basis = rng.normal(size=(r, G))
    Q = [rng.normal(size=(300, r)) @ basis + 0.05 * rng.normal(size=(300, G)) + 3.0 for _ in range(3)]
    T = rng.normal(size=(200, r)) @ basis + 0.05 * rng.normal(size=(200, G)) + 3.0
    p = PCAProjector(64).fit(Q)  # all objects' S^Q stacked
    np.testing.assert_allclose(p.mean_, np.concatenate(Q).mean(0))
    comps = p.components_.copy()
    y = p.transform(T)
    assert y.shape == (200, 64) and y.dtype == np.float32 and p.out_dim == 64
    np.testing.assert_array_equal(p.components_, comps)  # transforming S^T does not refit
    # reconstruction of held-out data beats a random 64-d orthonormal projection
    err_pca = np.linalg.norm(p.inverse_transform(y) - T)
    Qr, _ = np.linalg.qr(rng.normal(size=(G, 64)))
    Tc = T - p.mean_
    err_rnd = np.linalg.norm(Tc @ Qr @ Qr.T - Tc)
    assert err_pca < 0.2 * err_rnd


def test_pca_small_dim_pads_and_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    Q = rng.normal(size=(500, 21))
    p = PCAProjector(64).fit(Q)
    assert p.components_.shape == (21, 21)
    y = p.transform(Q[:10])
    assert y.shape == (10, 64) and np.all(y[:, 21:] == 0)
    p.save(tmp_path / "pca.safetensors")
    p2 = PCAProjector.load(tmp_path / "pca.safetensors")
    np.testing.assert_array_equal(p2.transform(Q[:10]), y)
    assert PCAProjector(64, pad=False).fit(Q).out_dim == 21


def test_saved_pca_has_the_umask_mode(tmp_path):
    """pca.safetensors gets the mode open() would give (0o666 & ~umask), not mkstemp's 0600."""
    path = tmp_path / "pca.safetensors"
    PCAProjector(4).fit(np.random.default_rng(2).normal(size=(20, 6))).save(path)
    um = os.umask(0)
    os.umask(um)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~um
