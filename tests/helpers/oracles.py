"""Diagnostic proposers (:class:`flose.inference.estimator.Proposer`) that replace the flow model's T_hat.

:class:`OracleProposer` returns the ground truth with a fraction of outliers: the upper bound the rest of the
pipeline allows (lifting, normalisation, solver, inversion, CSV). :class:`NullProposer` returns T turned by a
uniformly random rotation about its centroid, with the centroid put on the model's origin: what the pipeline
makes of proposals that know nothing but the object's position; the flow's margin over it is what it learned.
"""

from __future__ import annotations

import numpy as np

from flose.geometry.rigid import random_rotation


class OracleProposer:
    """``gt``: request key -> (R (3,3), t (3,) mm), model -> camera. Rows are the ground-truth ``R^T (T - t)`` in the
    normalised query frame, a random ``outlier_fraction`` of them moved to random places."""

    def __init__(self, gt: dict, outlier_fraction: float = 0.3, seed: int = 0):
        self.gt, self.outlier_fraction, self.seed = dict(gt), float(outlier_fraction), int(seed)

    def __call__(self, batch, cond, samples, requests) -> np.ndarray:
        rng = np.random.default_rng(self.seed)
        out = []
        for s, r in zip(samples, requests):
            R, t = self.gt[r.key]
            x = s.norm.query((s.norm.target_to_mm(s.t) - t) @ R)  # R^T (T - t), normalised query frame
            bad = rng.random(len(x)) < self.outlier_fraction
            x[bad] = rng.normal(0, 0.3, size=(int(bad.sum()), 3))
            out.append(x)
        return np.stack(out).astype(np.float32)


class NullProposer:
    """Each sample's T (normalised), centred on its centroid, turned by its own uniformly random rotation."""

    def __init__(self, seed: int = 0):
        self.seed = int(seed)

    def __call__(self, batch, cond, samples, requests) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 7])
        out = []
        for s in samples:
            T = s.norm.target_to_mm(s.t)
            x = (T - T.mean(0)) @ random_rotation(rng).T
            out.append(s.norm.query(x))
        return np.stack(out).astype(np.float32)


class MixedProposer:
    """The flow's T_hat for most hypotheses, a :class:`NullProposer` turn of T for every ``every``-th one (k % every ==
    every - 1, k the sample's index in the batch, hypotheses of one object consecutive): whether random starts add
    coverage the flow lacks, at the same H (the flow still samples every hypothesis; the cost is not the point)."""

    def __init__(self, flow, seed: int = 0, every: int = 2):
        self.flow, self.null, self.every = flow, NullProposer(seed), int(every)

    def __call__(self, batch, cond, samples, requests) -> np.ndarray:
        x = self.flow(batch, cond, samples, requests)
        nul = self.null(batch, cond, samples, requests)
        pick = (np.arange(len(samples)) % self.every) == self.every - 1
        x[pick] = nul[pick]
        return x


class Transformed:
    """Wraps a proposer and applies ``fn(x (N,3) in mm of the model frame, sample, request, k) -> (N,3) mm`` to every
    k-th sample's T_hat (e.g. turning it about a model axis)."""

    def __init__(self, base, fn):
        self.base, self.fn = base, fn

    def __call__(self, batch, cond, samples, requests) -> np.ndarray:
        x = self.base(batch, cond, samples, requests)
        for k, (s, r) in enumerate(zip(samples, requests)):
            y = self.fn(s.norm.query_to_mm(x[k]), s, r, k)
            if y is not None:
                x[k] = s.norm.query(y)
        return x
