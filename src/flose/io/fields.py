"""Checked reading of JSON values: numbers, vectors, ids and objects, each failing with a one-line
:class:`~flose.errors.FloseInputError` that names the file and the field."""

from __future__ import annotations

import math

import numpy as np

from flose.errors import FloseInputError


def vec(path, field, value, n, where=""):
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise FloseInputError(path, f"{where}{field} is not a list of numbers", f"{field} needs {n} numbers") from None
    if arr.size != n:
        hint = " (3x3 row-major)" if n == 9 else ""
        raise FloseInputError(path, f"{where}{field} has {arr.size} values, expected {n}{hint}", f"write {field} as {n} numbers")
    if not np.isfinite(arr).all():
        raise FloseInputError(path, f"{where}{field} contains NaN/inf", "fix the values")
    return arr


#: What a malformed JSON value raises in int()/float()/indexing; the readers turn these into FloseInputError.
BAD_VALUE = (KeyError, TypeError, ValueError, AttributeError, OverflowError, IndexError)


def number(path, field, value, where="", integer=False):
    """A finite number (an int when ``integer``) from a JSON value, or a one-line FloseInputError."""
    try:
        if isinstance(value, bool) or value is None or isinstance(value, (list, dict)):
            raise TypeError
        v = float(value)
        if not math.isfinite(v):
            raise ValueError
        if integer:
            if v != int(v):
                raise ValueError
            return int(v)
        return v
    except BAD_VALUE:
        kind = "an integer" if integer else "a finite number"
        raise FloseInputError(path, f"{where}{field} = {str(value)[:40]!r} is not {kind}", f"write {field} as {kind}") from None


def id_key(path, k, what="image id") -> int:
    """A JSON object key that must be an integer id ("0", "12")."""
    try:
        return int(k)
    except BAD_VALUE:
        raise FloseInputError(path, f"key {str(k)[:40]!r} is not an {what}", f"keys are integer {what}s") from None


def json_object(path, data, what, fix):
    if not isinstance(data, dict):
        raise FloseInputError(path, f"{what} is not a JSON object ({type(data).__name__})", fix)
    return data
