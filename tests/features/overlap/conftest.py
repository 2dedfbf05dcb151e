"""Fixtures of the overlap-encoder tests: one torch thread, a toy batch, an eval-mode cpu encoder."""

from __future__ import annotations

import pytest
import torch

from flose.features.overlap.encoder import OverlapEncoder
from tests.helpers.toy_overlap import make_toy_overlap_batch


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These tests run many small ops, where one thread avoids the threading overhead."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def toy2():
    return make_toy_overlap_batch(2, 160, generator=torch.Generator().manual_seed(3))


@pytest.fixture(scope="module")
def cpu_model():
    torch.manual_seed(0)
    return OverlapEncoder("cpu").eval()
