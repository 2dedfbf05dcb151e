"""BOP results and detections files: the results CSV (read and write, atomically) and the default-detections
JSON (COCO RLE masks), every reader failing with a one-line :class:`~flose.errors.FloseInputError`."""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError
from flose.io.fields import number
from flose.io.files import atomic_write_bytes, read_json
from flose.types import Estimate

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"


def write_results_csv(path: str | Path, estimates: list[Estimate]) -> None:
    """Write a BOP 2019 results CSV atomically. R row-major (9 numbers), t mm (3 numbers).

    Times must be equal within an image (BOP requires one time per image); checked here.
    """
    _check_times(path, estimates)
    buf = io.StringIO()
    buf.write(RESULTS_HEADER + "\n")
    for e in estimates:
        R = " ".join(f"{v:.10g}" for v in np.asarray(e.R, dtype=np.float64).reshape(9))
        t = " ".join(f"{v:.10g}" for v in np.asarray(e.t, dtype=np.float64).reshape(3))
        buf.write(f"{e.scene_id},{e.im_id},{e.obj_id},{e.score:.10g},{R},{t},{e.time:.6g}\n")
    atomic_write_bytes(path, buf.getvalue().encode("utf-8"))


def _check_times(path, estimates):
    times = {}
    for e in estimates:
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > 1e-9:
            raise FloseInputError(path, f"scene {e.scene_id} image {e.im_id}: estimates have different times ({times[key]} vs {e.time})",
                                  "BOP wants one time per image: the same value on every row of that image")
        times[key] = e.time


def read_results_csv(path: str | Path) -> list[Estimate]:
    """Read and validate a BOP 2019 results CSV the way the official checker does.

    Checks: the header, 7 columns per row, integer ids, finite score/time, 9 numbers in R forming a
    rotation (orthonormal to 1e-2; BOP evaluates whatever it gets but a non-rotation is a bug), 3 in t,
    and the same time on every row of an image.
    """
    path = Path(path)
    if not path.is_file():
        raise FloseInputError(path, "results file not found", "pass the CSV written by `flose predict`")
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = [l for l in text.splitlines() if l.strip()]
    if not lines:
        raise FloseInputError(path, "results file is empty", f"the first line must be '{RESULTS_HEADER}'")
    if lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        raise FloseInputError(path, f"line 1: header is {lines[0].strip()!r}", f"the first line must be '{RESULTS_HEADER}'")
    out = []
    for ln, row in enumerate(csv.reader(lines[1:]), start=2):
        if len(row) != 7:
            raise FloseInputError(path, f"line {ln}: {len(row)} columns, expected 7", RESULTS_HEADER)
        try:
            sc, im, ob = int(row[0]), int(row[1]), int(row[2])
        except ValueError:
            raise FloseInputError(path, f"line {ln}: scene_id/im_id/obj_id must be integers", "write ids without decimals") from None
        try:
            score = float(row[3])
            R = np.array([float(v) for v in row[4].split()], dtype=np.float64)
            t = np.array([float(v) for v in row[5].split()], dtype=np.float64)
            time = float(row[6])
        except ValueError:
            raise FloseInputError(path, f"line {ln}: score, R, t or time is not numeric", "R: 9 space-separated numbers, t: 3") from None
        if R.size != 9:
            raise FloseInputError(path, f"line {ln}: R has {R.size} values", "R is 9 space-separated numbers, row-major")
        if t.size != 3:
            raise FloseInputError(path, f"line {ln}: t has {t.size} values", "t is 3 space-separated numbers in mm")
        if not (np.isfinite(R).all() and np.isfinite(t).all() and math.isfinite(score) and math.isfinite(time)):
            raise FloseInputError(path, f"line {ln}: NaN/inf value", "write finite numbers")
        Rm = R.reshape(3, 3)
        if np.abs(Rm @ Rm.T - np.eye(3)).max() > 1e-2 or np.linalg.det(Rm) < 0:
            raise FloseInputError(path, f"line {ln}: R is not a rotation matrix", "R must be orthonormal with det +1 (row-major)")
        out.append(Estimate(sc, im, ob, score, Rm, t, time))
    _check_times(path, out)
    return out


# --------------------------------------------------------------------------------------------- detections
@dataclass(frozen=True)
class Detection:
    """One 2D detection (BOP default-detections JSON). bbox: [x, y, w, h] px; mask: (H,W) bool or None."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox: tuple
    mask: np.ndarray | None
    time: float = -1.0


def read_detections(path: str | Path) -> dict[tuple[int, int], list[Detection]]:
    """BOP default detections (COCO-style list with RLE ``segmentation``) -> {(scene_id, im_id): [Detection]}.

    Masks are decoded with pycocotools (both compressed string and uncompressed list RLE counts).
    """
    from pycocotools import mask as mask_utils

    path = Path(path)
    data = read_json(path, "detections file")
    if not isinstance(data, list):
        raise FloseInputError(path, "detections file is not a JSON list", "BOP: [{scene_id, image_id, category_id, score, bbox, segmentation}]")
    out: dict[tuple[int, int], list[Detection]] = defaultdict(list)
    for i, d in enumerate(data):
        where = f"entry {i}: "
        if not isinstance(d, dict) or not all(k in d for k in ("scene_id", "image_id", "category_id", "bbox")):
            raise FloseInputError(path, f"{where}needs scene_id, image_id, category_id, bbox", "BOP default detections format")
        sc, im, ob = (number(path, k, d[k], where, integer=True) for k in ("scene_id", "image_id", "category_id"))
        score = number(path, "score", d.get("score", 1.0), where)
        tm = number(path, "time", d.get("time", -1.0), where)
        bbox = d["bbox"]
        if not isinstance(bbox, (list, tuple)) or len(bbox) != 4:
            raise FloseInputError(path, f"{where}bbox {str(bbox)[:60]} is not [x, y, w, h]", "fix or regenerate the detections file")
        bbox = tuple(number(path, "bbox", v, where) for v in bbox)
        if score < 0.0:
            raise FloseInputError(path, f"{where}score {score} is negative (score >= 0, bbox [x, y, w, h] px)",
                                  "fix or regenerate the detections file")
        m = None
        seg = d.get("segmentation")
        if seg is not None:
            m = _decode_rle(path, seg, where, mask_utils)
        out[(sc, im)].append(Detection(sc, im, ob, score, bbox, m, tm))
    return dict(out)


def _rle_string_runs(s: str) -> list[int]:
    """The run lengths of a compressed COCO RLE string (pycocotools' rleFrString, in Python, to check them)."""
    cnts: list[int] = []
    p = 0
    while p < len(s):
        x = k = 0
        more = 1
        while more:
            if p >= len(s) or k > 7:
                raise ValueError("truncated RLE string")
            c = ord(s[p]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = c & 0x20
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(cnts) > 2:
            x += cnts[-2]
        cnts.append(x)
    return cnts


def _decode_rle(path, seg, where, mask_utils) -> np.ndarray:
    """A COCO RLE ``{size: [h, w], counts: str | [int]}`` -> (h, w) bool, checked before pycocotools sees it (it
    trusts its input: a wrong size or count list could read out of bounds or allocate without limit)."""
    fix = "{size: [h, w], counts: RLE string or list of run lengths}"
    if not isinstance(seg, dict) or not isinstance(seg.get("size"), (list, tuple)) or len(seg["size"]) != 2:
        raise FloseInputError(path, f"{where}segmentation is not a COCO RLE", fix)
    h, w = (number(path, "segmentation.size", v, where, integer=True) for v in seg["size"])
    if not (0 < h <= 20_000 and 0 < w <= 20_000):
        raise FloseInputError(path, f"{where}segmentation is not a COCO RLE (size {h} x {w})", fix)
    counts = seg.get("counts")
    try:
        if isinstance(counts, list):
            runs = [number(path, "segmentation.counts", c, where, integer=True) for c in counts]
            if any(c < 0 for c in runs) or sum(runs) != h * w:
                raise ValueError
            rle = mask_utils.frPyObjects({"size": [h, w], "counts": runs}, h, w)
        elif isinstance(counts, str) and counts.isascii() and all(48 <= ord(ch) < 112 for ch in counts):
            runs = _rle_string_runs(counts)
            if any(c < 0 or c >= 2 ** 32 for c in runs) or sum(runs) != h * w:
                raise ValueError
            rle = {"size": [h, w], "counts": counts.encode("ascii")}
        else:
            raise ValueError
        m = np.asarray(mask_utils.decode(rle), dtype=bool)
    except FloseInputError:
        raise
    except Exception:  # noqa: BLE001 (pycocotools raises assorted types for bad RLE)
        raise FloseInputError(path, f"{where}segmentation is not a COCO RLE", fix) from None
    if m.shape != (h, w):
        raise FloseInputError(path, f"{where}segmentation decodes to {m.shape}, not its size {h} x {w}", fix)
    return m
