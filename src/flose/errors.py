"""User-facing errors.

Every mistake a user can make with their data (a missing file, a malformed JSON, depth in the
wrong units, ...) raises :class:`FloseInputError` with a one-line message that names the file,
the field and the likely fix. The CLI prints that line and exits with status 2, without a
traceback. Programming errors stay ordinary exceptions.
"""

from __future__ import annotations

from pathlib import Path


class FloseInputError(Exception):
    """Bad user input. ``str(err)`` is one line: ``<file>: <field>: <problem> (<fix>)``."""

    def __init__(self, path: str | Path | None, problem: str, fix: str | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.problem = problem
        self.fix = fix
        self.field = field
        parts = []
        if self.path:
            parts.append(self.path)
        if field:
            parts.append(field)
        msg = ": ".join(parts + [problem]) if parts else problem
        if fix:
            msg += f" (fix: {fix})"
        super().__init__(msg)

    def __reduce__(self):
        # picklable with its fields (an error raised in a `flose evaluate --workers` process reaches the parent)
        return (type(self), (self.path, self.problem, self.fix, self.field))


def import_open3d():
    """The ``open3d`` module, or a :class:`FloseInputError` naming what is missing and the fix.

    Open3D's wheel links Debian's ``libusb-1.0-0`` at import time; a machine without it otherwise gets a
    traceback from deep inside the first stage that touches a point cloud.
    """
    try:
        import open3d
    except ImportError as exc:
        if "libusb" in str(exc):
            raise FloseInputError(None, f"Open3D cannot load a system library ({exc})",
                                  "install Debian's libusb-1.0-0: sudo apt-get install -y libusb-1.0-0") from exc
        raise FloseInputError(None, f"Open3D cannot be imported ({exc})",
                              "pip install open3d-cpu, or reinstall flose with pip install -e .") from exc
    return open3d
