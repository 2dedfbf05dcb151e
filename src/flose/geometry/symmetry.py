"""Object symmetries in the BOP format, and their discretisation for MSSD/MSPD.

``models_info.json`` (BOP) describes the symmetries of an object model in the model frame:

``symmetries_discrete``
    A list of 4x4 rigid transforms, each stored as 16 numbers in row-major order; the
    translation (last column) is in millimetres. The identity is implied and not listed.
``symmetries_continuous``
    A list of ``{"axis": [x, y, z], "offset": [x, y, z]}``: a rotational symmetry about the
    line through ``offset`` (mm) with direction ``axis``.

:func:`symmetry_transformations` turns such an annotation into the finite set of transforms
that the BOP toolkit (``misc.get_symmetry_transformations``) uses for MSSD and MSPD, in the
same order and with the same discretisation:

1. The discrete set starts with the identity, followed by the listed transforms.
2. Each continuous symmetry is discretised into ``n = ceil(pi / max_sym_disc_step)`` rotations
   by the angles ``i * 2 pi / n``, ``i = 0 .. n-1``, about ``axis``, each with translation
   ``t = offset - R @ offset``. Several continuous symmetries are concatenated.
3. If there is any continuous step, every step is composed with every discrete transform
   (identity included), discrete index outermost: ``R = Rc @ Rd``, ``t = Rc @ td + tc``.
   Otherwise the discrete set is the result.

A symmetry ``(Rs, ts)`` maps model points ``x -> Rs @ x + ts``; a pose ``(R, t)`` is equivalent
to ``(R @ Rs, R @ ts + t)``. Units follow :mod:`flose.conventions` (mm).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from flose.conventions import MAX_SYM_DISC_STEP
from flose.types import Symmetries
from flose.errors import FloseInputError

__all__ = [
    "symmetry_transformations",
    "parse_symmetries",
    "symmetries_to_json",
    "axis_angle_matrix",
]


def axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by ``angle`` (radians, right-handed) about ``axis`` (any non-zero (3,) vector).

    Returns a (3, 3) float64 matrix, ``cos a * I + (1 - cos a) * u u^T + sin a * [u]_x`` with
    ``u = axis / |axis|``.
    """
    u = np.asarray(axis, dtype=np.float64).reshape(3)
    u = u / math.sqrt(float(np.dot(u, u)))
    c = math.cos(angle)
    s = math.sin(angle)
    cross = np.array(
        [[0.0, -u[2], u[1]],
         [u[2], 0.0, -u[0]],
         [-u[1], u[0], 0.0]]
    )
    return np.diag([c, c, c]) + np.outer(u, u) * (1.0 - c) + cross * s


def symmetry_transformations(
    sym: Symmetries, max_sym_disc_step: float = MAX_SYM_DISC_STEP
) -> tuple[np.ndarray, np.ndarray]:
    """The finite set of symmetry transforms used by MSSD and MSPD (BOP toolkit order).

    sym: the object's symmetry annotation (see :class:`flose.types.Symmetries`).
    max_sym_disc_step: the BOP ``max_sym_disc_step`` (0.01 for BOP 2019): a continuous
        symmetry is discretised into ``ceil(pi / max_sym_disc_step)`` steps.

    Returns ``(Rs, ts)``: Rs (S, 3, 3) float64 rotations and ts (S, 3) float64 translations in
    mm. Index 0 is always the identity. S = (1 + D) * max(1, C) where D is the number of
    discrete symmetries and C the total number of continuous steps.
    """
    if not max_sym_disc_step > 0:
        raise ValueError(f"max_sym_disc_step must be > 0, got {max_sym_disc_step}")

    disc = np.asarray(sym.discrete, dtype=np.float64).reshape(-1, 4, 4)
    Rd = np.concatenate([np.eye(3)[None], disc[:, :3, :3]], axis=0)  # (1+D, 3, 3)
    td = np.concatenate([np.zeros((1, 3)), disc[:, :3, 3]], axis=0)  # (1+D, 3)

    Rc_list = []
    tc_list = []
    for axis, offset in sym.continuous:
        offset = np.asarray(offset, dtype=np.float64).reshape(3)
        n = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / n
        for i in range(n):
            R = axis_angle_matrix(axis, i * step)
            Rc_list.append(R)
            tc_list.append(-R.dot(offset) + offset)

    if not Rc_list:
        return np.ascontiguousarray(Rd), np.ascontiguousarray(td)

    Rc = np.stack(Rc_list)  # (C, 3, 3)
    tc = np.stack(tc_list)  # (C, 3)
    # Discrete index outermost, continuous innermost: index = d * C + c.
    Rs = np.einsum("cij,djk->dcik", Rc, Rd).reshape(-1, 3, 3)
    ts = (np.einsum("cij,dj->dci", Rc, td) + tc[None]).reshape(-1, 3)
    return np.ascontiguousarray(Rs), np.ascontiguousarray(ts)


def _numbers(value, n: int, path, field: str, what: str) -> np.ndarray:
    """A list of exactly ``n`` finite numbers, else FloseInputError."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        raise FloseInputError(path, f"{what} must be a list of {n} numbers, got {value!r}", field=field)
    if len(value) != n:
        raise FloseInputError(
            path, f"{what} must have {n} numbers, got {len(value)}",
            fix="BOP stores 4x4 transforms as 16 row-major numbers and vectors as 3 numbers",
            field=field,
        )
    try:
        arr = np.array([float(v) for v in value], dtype=np.float64)
    except (TypeError, ValueError):
        raise FloseInputError(path, f"{what} contains a non-number: {value!r}", field=field) from None
    if not np.all(np.isfinite(arr)):
        raise FloseInputError(path, f"{what} contains a non-finite value: {value!r}", field=field)
    return arr


def parse_symmetries(entry: Mapping, path: str | Path | None = None) -> Symmetries:
    """Parse the symmetry fields of one ``models_info.json`` entry.

    entry: the dict of one object (``{"diameter": ..., "symmetries_discrete": [...], ...}``);
        missing symmetry keys mean no symmetry of that kind.
    path: the file the entry came from (only used in error messages).

    ``symmetries_discrete``: each item is 16 numbers, a row-major 4x4 rigid transform whose
    bottom row is ``0 0 0 1`` and whose 3x3 block is a rotation (tolerance 1e-3).
    ``symmetries_continuous``: each item is ``{"axis": 3 numbers (non-zero), "offset": 3
    numbers (mm; optional, default 0)}``.

    Raises :class:`FloseInputError` on malformed values.
    """
    if not isinstance(entry, Mapping):
        raise FloseInputError(path, f"a models_info entry must be a JSON object, got {type(entry).__name__}")

    discrete = []
    raw_disc = entry.get("symmetries_discrete", None)
    if raw_disc is not None:
        if isinstance(raw_disc, (str, bytes, Mapping)) or not hasattr(raw_disc, "__len__"):
            raise FloseInputError(path, "must be a list of 16-number transforms", field="symmetries_discrete")
        for i, item in enumerate(raw_disc):
            field = f"symmetries_discrete[{i}]"
            m = _numbers(item, 16, path, field, "a discrete symmetry").reshape(4, 4)
            if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
                raise FloseInputError(
                    path, f"bottom row of the 4x4 transform is {m[3].tolist()}, not [0, 0, 0, 1]",
                    fix="store the transform row-major, translation in the last column", field=field,
                )
            R = m[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) <= 0:
                raise FloseInputError(
                    path, "the 3x3 block of the transform is not a rotation",
                    fix="a symmetry must be a rigid transform (orthonormal, det +1)", field=field,
                )
            discrete.append(m)

    continuous = []
    raw_cont = entry.get("symmetries_continuous", None)
    if raw_cont is not None:
        if isinstance(raw_cont, (str, bytes, Mapping)) or not hasattr(raw_cont, "__len__"):
            raise FloseInputError(path, "must be a list of {axis, offset} objects", field="symmetries_continuous")
        for i, item in enumerate(raw_cont):
            field = f"symmetries_continuous[{i}]"
            if not isinstance(item, Mapping) or "axis" not in item:
                raise FloseInputError(
                    path, f"must be an object with 'axis' (and 'offset'), got {item!r}", field=field
                )
            axis = _numbers(item["axis"], 3, path, field + ".axis", "the axis")
            if float(np.linalg.norm(axis)) < 1e-12:
                raise FloseInputError(path, "the axis is the zero vector", fix="give a non-zero direction",
                                      field=field + ".axis")
            offset = _numbers(item.get("offset", [0.0, 0.0, 0.0]), 3, path, field + ".offset", "the offset")
            continuous.append((axis, offset))

    disc_arr = np.stack(discrete) if discrete else np.zeros((0, 4, 4))
    return Symmetries(discrete=disc_arr, continuous=tuple(continuous))


def symmetries_to_json(sym: Symmetries) -> dict:
    """The inverse of :func:`parse_symmetries`: the symmetry keys of a ``models_info.json`` entry.

    Keys with no symmetry are omitted (as in BOP). Values are plain Python floats.
    """
    out: dict = {}
    disc = np.asarray(sym.discrete, dtype=np.float64).reshape(-1, 4, 4)
    if len(disc):
        out["symmetries_discrete"] = [[float(v) for v in m.reshape(16)] for m in disc]
    if len(sym.continuous):
        out["symmetries_continuous"] = [
            {
                "axis": [float(v) for v in np.asarray(axis, dtype=np.float64).reshape(3)],
                "offset": [float(v) for v in np.asarray(offset, dtype=np.float64).reshape(3)],
            }
            for axis, offset in sym.continuous
        ]
    return out
