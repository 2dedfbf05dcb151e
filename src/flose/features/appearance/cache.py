"""The on-disk cache of query features: one safetensors file per query, keyed by everything it depends on.

``cache_dir`` holds one file per (object mesh, backend identity incl. a weight fingerprint, view
settings, points hash).  The full key is stored in the file's metadata and checked on load, so a
digest collision or a stale file is recomputed, never used; a truncated or corrupt file is recomputed
too.  Files are written atomically through :func:`flose.io.files.atomic_write_bytes` (no half-written
entries, and the usual ``0o666 & ~umask`` mode).  No pickle anywhere.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import safetensors.numpy
from safetensors import safe_open

from flose.features.appearance.backend import AppearanceBackend
from flose.geometry.mesh import hash_arrays, mesh_content_hash
from flose.io.files import atomic_write_bytes
from flose.types import ObjectModel

__all__ = ["cache_entry", "load_entry", "save_entry"]


def cache_entry(cache_dir: str | Path, backend: AppearanceBackend, model: ObjectModel, points: np.ndarray,
                settings: dict) -> tuple[Path, str]:
    """(file path, full key) of the query features of ``points`` (N, 3) float64 on ``model``.

    settings: the view settings as a JSON-able dict, with the resolved image size.
    """
    key = json.dumps({
        "v": 1, "obj_id": int(model.obj_id), "model": mesh_content_hash(model), "points": hash_arrays(points),
        "backend": backend.cache_key, "settings": settings,
    }, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:20]
    safe_name = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in backend.name)
    return Path(cache_dir) / f"query_{safe_name}_obj{int(model.obj_id):06d}_{digest}.safetensors", key


def load_entry(path: Path, key: str) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(features (N, G) float32, counts (N,) int64, coverage) stored under ``key``; None if absent or unusable."""
    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            if meta.get("key") != key:
                return None
            feats = f.get_tensor("features")
            counts = f.get_tensor("counts")
        return feats, counts.astype(np.int64), float(meta["coverage"])
    except Exception:  # a truncated/corrupt cache file is recomputed
        return None


def save_entry(path: Path, key: str, features: np.ndarray, counts: np.ndarray, coverage: float) -> None:
    """Store one query's features under ``key`` (atomically; the coverage is kept exactly, as ``repr``)."""
    tensors = {"features": features.astype(np.float32), "counts": counts.astype(np.int64)}
    data = safetensors.numpy.save({k: np.ascontiguousarray(v) for k, v in tensors.items()},
                                  metadata={"key": key, "coverage": repr(float(coverage))})
    atomic_write_bytes(path, data)
