"""PCA of appearance features from G to F dims, fitted on the query features only.

The basis is fitted on S^Q (all objects of a dataset stacked) and applied unchanged to S^Q and every
S^T, so target features never influence the projection.  Saved as safetensors (arrays + metadata).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import safetensors.numpy
from safetensors import safe_open

from flose.io.files import atomic_write_bytes

__all__ = ["PCAProjector"]


class PCAProjector:
    """PCA from G to ``n_components`` (F = 64) dims, fitted on S^Q only, applied to S^Q and every S^T.

    Fit once per *dataset* on all objects' query features stacked (pass the list): the flow model is
    one per dataset, so all objects must share one feature space (a per-object basis would give a
    dimension a different meaning per object).  Fitting on one object's S^Q is the same call.

    If fewer than F directions exist (G < F, e.g. ``rgb`` with G = 21, or too few samples), the k
    available components are kept and the output is zero-padded to F (``pad=True``), so shapes stay
    fixed downstream; the zero columns change neither L2 norms nor what a linear layer can express.
    Plain projection (no whitening): ``y = (x - mean) @ components.T``.
    """

    def __init__(self, n_components: int = 64, pad: bool = True):
        self.n_components = int(n_components)
        self.pad = bool(pad)
        self.mean_: np.ndarray | None = None
        self.components_: np.ndarray | None = None  # (k, G)
        self.explained_variance_: np.ndarray | None = None  # (k,)

    @classmethod
    def from_arrays(cls, n_components: int, mean: np.ndarray, components: np.ndarray,
                    explained_variance: np.ndarray, pad: bool = True) -> "PCAProjector":
        """A fitted projector from its arrays: mean (G,), components (k, G), explained_variance (k,)."""
        p = cls(n_components, pad)
        p.mean_, p.components_, p.explained_variance_ = mean, components, explained_variance
        return p

    @property
    def out_dim(self) -> int:
        if self.pad or self.components_ is None:
            return self.n_components
        return len(self.components_)

    def fit(self, features_q: np.ndarray | Sequence[np.ndarray]) -> "PCAProjector":
        if not isinstance(features_q, np.ndarray):
            features_q = np.concatenate([np.asarray(f).reshape(len(f), -1) for f in features_q], axis=0)
        X = np.asarray(features_q, dtype=np.float64)
        if X.ndim != 2 or len(X) < 2:
            raise ValueError(f"PCA needs (n >= 2, G) features, got {X.shape}")
        self.mean_ = X.mean(0)
        Xc = X - self.mean_
        cov = (Xc.T @ Xc) / (len(X) - 1)
        w, V = np.linalg.eigh(cov)
        order = np.argsort(w)[::-1]
        w, V = w[order], V[:, order]
        k = min(self.n_components, X.shape[1], len(X) - 1)
        tol = max(w[0], 0.0) * 1e-10
        k = max(1, min(k, int((w > tol).sum())))
        comps = V[:, :k].T.copy()
        # deterministic signs: the largest |loading| of each component is positive
        flip = np.sign(comps[np.arange(k), np.abs(comps).argmax(1)])
        comps *= flip[:, None]
        self.components_ = comps
        self.explained_variance_ = w[:k].copy()
        return self

    def transform(self, features: np.ndarray) -> np.ndarray:
        if self.components_ is None:
            raise RuntimeError("PCAProjector.fit first")
        X = np.asarray(features, dtype=np.float64)
        Y = (X - self.mean_) @ self.components_.T
        if self.pad and Y.shape[1] < self.n_components:
            Y = np.concatenate([Y, np.zeros((len(Y), self.n_components - Y.shape[1]))], axis=1)
        return Y.astype(np.float32)

    def inverse_transform(self, y: np.ndarray) -> np.ndarray:
        """(M, F) projections -> (M, G) reconstructions in feature space (padding columns ignored).

        Not used by the pipeline; it lets tests measure how much of held-out features the basis keeps.
        """
        k = len(self.components_)
        return (np.asarray(y, dtype=np.float64)[:, :k] @ self.components_ + self.mean_).astype(np.float32)

    def save(self, path: str | Path) -> None:
        if self.components_ is None:
            raise RuntimeError("PCAProjector.fit first")
        tensors = {"mean": self.mean_, "components": self.components_, "explained_variance": self.explained_variance_}
        data = safetensors.numpy.save({k: np.ascontiguousarray(v) for k, v in tensors.items()},
                                      metadata={"n_components": str(self.n_components), "pad": str(self.pad)})
        atomic_write_bytes(Path(path), data)

    @classmethod
    def load(cls, path: str | Path) -> "PCAProjector":
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            return cls.from_arrays(int(meta.get("n_components", 64)), f.get_tensor("mean"), f.get_tensor("components"),
                                   f.get_tensor("explained_variance"), meta.get("pad", "True") == "True")
