"""A machine without Open3D's system library gets one line naming the fix, not a traceback.

Open3D's wheel links Debian's libusb-1.0-0 when it is imported; the first stage that touches a point cloud or a
mesh raised a bare ImportError from deep inside a library before ``flose.errors.import_open3d``.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from flose.cli import main
from flose.errors import FloseInputError, import_open3d
from flose.geometry.pointcloud import estimate_normals


class _NoLibusb:
    """A meta-path finder that fails ``import open3d`` as the wheel does without libusb."""

    def find_spec(self, name, path=None, target=None):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory")
        return None


@pytest.fixture
def no_libusb(monkeypatch):
    for name in [m for m in sys.modules if m == "open3d" or m.startswith("open3d.")]:
        monkeypatch.delitem(sys.modules, name)
    finder = _NoLibusb()
    monkeypatch.setattr(sys, "meta_path", [finder] + sys.meta_path)
    yield


def test_import_open3d_names_the_debian_package(no_libusb):
    with pytest.raises(FloseInputError, match="apt-get install -y libusb-1.0-0"):
        import_open3d()


def test_a_stage_that_needs_open3d_raises_the_same_error(no_libusb):
    with pytest.raises(FloseInputError, match="libusb-1.0-0"):
        estimate_normals(np.random.default_rng(0).normal(size=(20, 3)))


def test_cli_prints_one_line_and_exits_2(no_libusb, tmp_path, capsys):
    rc = main(["synth", "--out", str(tmp_path / "ds"), "--scenes", "1", "--images-per-scene", "1",
               "--splits", "test"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "libusb-1.0-0" in lines[0], err


def test_with_open3d_present_it_is_the_module():
    o3d = import_open3d()
    assert hasattr(o3d, "geometry")
