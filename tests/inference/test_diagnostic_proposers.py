"""The diagnostic proposers of the benchmarks (tests/helpers/oracles.py): null and mixed proposals."""

import numpy as np

from tests.helpers.oracles import MixedProposer, NullProposer


class _Norm:
    """Stand-in normalisation: target points are stored / 10, query points * 10 (mm)."""

    def target_to_mm(self, x):
        return x * 10.0

    def query(self, x_mm):
        return x_mm / 10.0


class _Sample:
    def __init__(self, t):
        self.t, self.norm = t, _Norm()


def _samples(n=6, pts=40, seed=0):
    rng = np.random.default_rng(seed)
    return [_Sample(rng.normal(size=(pts, 3)) * [3.0, 2.0, 1.0] + rng.normal(size=3)) for _ in range(n)]


def test_null_turns_the_centred_target_by_a_rotation():
    samples = _samples()
    out = NullProposer(seed=3)(None, None, samples, [None] * len(samples))
    assert out.shape == (6, 40, 3) and out.dtype == np.float32
    for s, x in zip(samples, out):
        T = s.t * 10.0
        Tc = T - T.mean(0)
        X = x * 10.0
        assert np.allclose(X.mean(0), 0.0, atol=1e-4)  # centred on the model origin
        assert np.allclose(np.linalg.norm(X, axis=1), np.linalg.norm(Tc, axis=1), atol=1e-3)  # a rigid turn
        assert not np.allclose(X, Tc, atol=1e-2)  # and not the identity
    again = NullProposer(seed=3)(None, None, samples, [None] * len(samples))
    assert np.array_equal(out, again)


def test_mixed_replaces_every_other_hypothesis_by_a_null_one():
    samples = _samples()
    flow = lambda batch, cond, ss, reqs: np.full((len(ss), 40, 3), 7.0, dtype=np.float32)
    out = MixedProposer(flow, seed=3, every=2)(None, None, samples, [None] * len(samples))
    null = NullProposer(seed=3)(None, None, samples, [None] * len(samples))
    for k in range(len(samples)):
        if k % 2 == 1:
            assert np.array_equal(out[k], null[k])
        else:
            assert np.all(out[k] == 7.0)
