"""Backend registry: spec strings, unknown names, registering a new backend."""

import pytest

from flose.errors import FloseInputError
from flose.features.appearance.backend import AppearanceBackend
from flose.features.appearance.registry import available_backends, make_backend, parse_spec, register_backend
from tests.helpers.appearance_objects import PatchMean


def test_registry_and_specs():
    assert {"rgb", "xfeat", "dinov2", "dinov2-onnx"} <= set(available_backends())
    assert parse_spec("dinov2:/w/dinov2-giant,input_size=448,dtype=float16") == (
        "dinov2", "/w/dinov2-giant", {"input_size": 448, "dtype": "float16"})
    assert parse_spec("rgb") == ("rgb", None, {})
    with pytest.raises(FloseInputError):
        make_backend("no-such-backend")
    with pytest.raises(FloseInputError):
        parse_spec("rgb,input_size")
    b = make_backend("rgb,input_size=64")
    assert isinstance(b, AppearanceBackend) and b.input_size == 64 and b.dim == 21
    assert make_backend(b) is b
    register_backend("patchmean", lambda arg=None, **kw: PatchMean(arg, **kw))
    assert isinstance(make_backend("patchmean,input_size=56"), PatchMean)
