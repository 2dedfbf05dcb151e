"""On-disk shards of lifted training targets, read back one instance at a time through memory maps of its rows.

Layout of one cache (``RUN_DIR/cache/targets_SPLIT_KEY/``, ``KEY`` = the hash of every setting the targets
depend on, :meth:`flose.training.data.TrainData.cache_key`):

* ``query.safetensors``: the query side, written once by rank 0 before any shard: ``query_features_<obj>``
  (M, F) float16 and the PCA basis (``pca_mean`` (G,), ``pca_components`` (F, G), ``pca_explained_variance``
  (F,), float64); absent without appearance features. Every shard's features are projected with this basis.
* ``shard-NNNNN.safetensors``: the instances of images ``NNNNN * K .. NNNNN * K + K - 1`` of the split (K images
  per shard, in the one-process image order), concatenated: ``points`` (P, 3) float32 mm and ``normals`` (P, 3)
  float32 (camera frame), ``pixels`` (P, 2) int32 (u, v), ``edge_dist`` (P,) float32 px, ``features`` (P, F)
  float16 (optional); per instance ``offsets`` (n + 1,) int64 into P, ``ids`` (n, 5) int64 (scene_id, im_id,
  gt_id, obj_id, val), ``R`` (n, 3, 3) and ``t`` (n, 3) float64 (GT pose, mm). Its metadata holds the key.
* ``shard-NNNNN.done``: the completion marker (JSON: key, images, instances, skipped-for-units count), written
  after the shard file; a shard without its marker is prepared again.
* ``index.safetensors``: written last by rank 0: per instance ``shard``, ``start``, ``length`` (int64: where
  its points are), ``ids``, ``R``, ``t``, the query side's tensors, metadata ``key`` and the shard count.

Every file is written atomically (temporary file + ``os.replace``). A file whose ``key`` differs from the
expected one is refused (:class:`~flose.errors.FloseInputError`), never mixed in.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open

from flose.checkpoint import (
    load_safetensors,
    load_safetensors_metadata,
    save_safetensors,
)
from flose.errors import FloseInputError
from flose.io.files import write_json
from flose.samples import TargetCloud

#: bumped whenever the layout above changes (part of the cache key)
FORMAT = "shards-1"


def shard_path(cache: Path, s: int) -> Path:
    return cache / f"shard-{s:05d}.safetensors"


def marker_path(cache: Path, s: int) -> Path:
    return cache / f"shard-{s:05d}.done"


def check_key(path: Path, key: str) -> None:
    """Refuse a cache file made with other settings (its metadata ``key`` is not ``key``)."""
    got = load_safetensors_metadata(path).get("key")
    if got != key:
        raise FloseInputError(path, f"cache file was made with other settings (key {got}, expected {key})",
                              f"delete {path.parent} to prepare it again")


def shard_done(cache: Path, s: int, key: str) -> dict | None:
    """The marker of finished shard ``s`` (a dict), or None when the shard is missing or unfinished.
    A finished shard of another key raises."""
    m, p = marker_path(cache, s), shard_path(cache, s)
    if not (m.is_file() and p.is_file()):
        return None
    try:
        info = json.loads(m.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if info.get("key") != key:
        raise FloseInputError(m, f"shard marker was made with other settings (key {info.get('key')}, expected {key})",
                              f"delete {cache} to prepare it again")
    check_key(p, key)
    return info


def remove_stale(cache: Path, s: int) -> None:
    """Delete the temporary files a killed write of shard ``s`` (or its marker) left behind."""
    for p in list(cache.glob(f".shard-{s:05d}.*.tmp")):
        p.unlink(missing_ok=True)


def write_shard(cache: Path, s: int, key: str, clouds: list[TargetCloud], rows: list[dict], n_images: int,
                units_bad: int = 0, units_first: str | None = None) -> None:
    """Write shard ``s`` (its instances ``clouds`` with their ``rows``: scene_id, im_id, gt_id, obj_id, R, t,
    val), then its completion marker."""
    off = np.cumsum([0] + [len(c.points) for c in clouds]).astype(np.int64)
    t: dict[str, torch.Tensor] = {"offsets": torch.from_numpy(off),
                                  "ids": torch.tensor([[x["scene_id"], x["im_id"], x["gt_id"], x["obj_id"], int(x["val"])]
                                                       for x in rows], dtype=torch.int64).reshape(-1, 5),
                                  "R": torch.tensor(np.array([x["R"] for x in rows], dtype=np.float64).reshape(-1, 3, 3)),
                                  "t": torch.tensor(np.array([x["t"] for x in rows], dtype=np.float64).reshape(-1, 3))}
    if clouds:
        cat = lambda name: np.concatenate([getattr(c, name) for c in clouds])
        t |= {"points": torch.from_numpy(cat("points").astype(np.float32)),
              "normals": torch.from_numpy(cat("normals").astype(np.float32)),
              "pixels": torch.from_numpy(cat("pixels").astype(np.int32)),
              "edge_dist": torch.from_numpy(cat("edge_dist").astype(np.float32))}
        if clouds[0].features is not None:
            t["features"] = torch.from_numpy(cat("features").astype(np.float16))
    save_safetensors(shard_path(cache, s), t, {"key": key, "shard": s})
    write_json(marker_path(cache, s), {"key": key, "shard": s, "images": n_images, "instances": len(clouds),
                                       "units_bad": units_bad, "units_first": units_first})


def write_query(cache: Path, key: str, query_features: dict[int, np.ndarray], pca) -> None:
    t = {f"query_features_{o}": torch.from_numpy(np.asarray(f, dtype=np.float16)) for o, f in query_features.items()}
    t |= {"pca_mean": torch.from_numpy(pca.mean_), "pca_components": torch.from_numpy(pca.components_),
          "pca_explained_variance": torch.from_numpy(pca.explained_variance_)}
    save_safetensors(cache / "query.safetensors", t, {"key": key})


def read_query(cache: Path, key: str) -> dict[str, torch.Tensor] | None:
    p = cache / "query.safetensors"
    if not p.is_file():
        return None
    check_key(p, key)
    return {k: v.clone() for k, v in load_safetensors(p).items()}  # copies: the file does not stay mapped


def write_index(cache: Path, key: str, n_shards: int) -> None:
    """The index of all finished shards 0 .. n_shards - 1 (each must have its marker), with the query side."""
    cols: dict[str, list] = {k: [] for k in ("shard", "start", "length", "ids", "R", "t")}
    units_bad = n_kept = 0
    units_first = None
    for s in range(n_shards):
        info = shard_done(cache, s, key)
        if info is None:
            raise FloseInputError(shard_path(cache, s), "shard missing or unfinished", "run the preparation again")
        units_bad += int(info.get("units_bad", 0))
        n_kept += int(info["instances"])
        units_first = units_first or info.get("units_first")
        with safe_open(str(shard_path(cache, s)), framework="np") as f:
            off = f.get_tensor("offsets")
            n = len(off) - 1
            cols["shard"].append(np.full(n, s, dtype=np.int64))
            cols["start"].append(off[:-1])
            cols["length"].append(np.diff(off))
            for k in ("ids", "R", "t"):
                cols[k].append(f.get_tensor(k))
    empty = {"ids": (0, 5), "R": (0, 3, 3), "t": (0, 3)}
    t = {k: torch.from_numpy(np.concatenate(v) if v else np.zeros(empty.get(k, (0,)), dtype=np.float64 if k in "Rt" else np.int64))
         for k, v in cols.items()}
    q = read_query(cache, key)
    if q is not None:
        t |= q
    meta = {"key": key, "format": FORMAT, "shards": n_shards, "units_bad": units_bad, "units_first": units_first or "",
            "instances": n_kept}
    save_safetensors(cache / "index.safetensors", t, meta)


def read_index(cache: Path, key: str) -> tuple[dict[str, np.ndarray], dict[str, str]] | None:
    """(tensors as numpy, metadata) of the finished index, None when there is none; another key raises."""
    p = cache / "index.safetensors"
    if not p.is_file():
        return None
    check_key(p, key)
    meta = load_safetensors_metadata(p)
    with safe_open(str(p), framework="np") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, meta


_DTYPES = {"F64": np.float64, "F32": np.float32, "F16": np.float16, "I64": np.int64, "I32": np.int32}


def read_header(path: Path) -> tuple[int, dict]:
    """(byte offset of the data, {name: (dtype, shape, (begin, end))}) of a safetensors file (its JSON header)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        head = json.loads(f.read(n))
    head.pop("__metadata__", None)
    return 8 + n, {k: (np.dtype(_DTYPES[v["dtype"]]), tuple(v["shape"]), tuple(v["data_offsets"])) for k, v in head.items()}


class ShardReader:
    """One instance's arrays at a time from the shard files: each slice is memory-mapped (``numpy.memmap`` of
    exactly its rows, at the offsets of the safetensors header), copied and unmapped again, so no page of a shard
    stays in the process (a map held open per shard would keep the pages read around each slice resident: RSS
    growing with the shards touched). Only the parsed headers are kept, per process."""

    def __init__(self, cache: Path):
        self.cache = Path(cache)
        self._heads: dict[int, tuple[int, dict]] = {}

    def reset(self) -> None:
        self._heads = {}

    def _slice(self, s: int, name: str, a: int, b: int) -> np.ndarray | None:
        head = self._heads.get(s)
        if head is None:
            head = self._heads[s] = read_header(shard_path(self.cache, s))
        base, tensors = head
        if name not in tensors:
            return None
        dtype, shape, (begin, _) = tensors[name]
        row = int(np.prod(shape[1:], dtype=np.int64))
        if b <= a:
            return np.zeros((0, *shape[1:]), dtype)
        mm = np.memmap(shard_path(self.cache, s), dtype=dtype, mode="r", offset=base + begin + a * row * dtype.itemsize,
                       shape=(b - a, *shape[1:]))
        out = np.array(mm)
        del mm  # unmapped: the pages leave the process
        return out

    def read(self, shard: int, start: int, length: int) -> TargetCloud:
        """The TargetCloud of one instance: points/normals float64 (M, 3) mm (from the float32 on disk),
        pixels (M, 2) int32, edge_dist (M,) float32, features (M, F) float16 or None."""
        s, a, b = int(shard), int(start), int(start) + int(length)
        get = lambda k: self._slice(s, k, a, b)  # noqa: E731
        return TargetCloud(get("points").astype(np.float64), get("normals").astype(np.float64), get("pixels"),
                           get("edge_dist"), get("features"))
