"""Fuzz the readers: seeded, deterministic mutations of valid files (results CSV, detections JSON, scene JSONs,
camera.json, PLY, PNG). Each input must give a valid parse or a one-line FloseInputError, never another exception.
At least 10,000 inputs in well under a minute on one core (counted in docs/reliability.md)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from flose.errors import FloseInputError
from flose.io.bop import BopDataset, parse_camera, read_camera
from flose.io.results import read_detections, read_results_csv
from flose.io.files import encode_png, read_depth, read_mask, read_rgb
from flose.io.mesh import load_mesh

SEED = 20240601
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")
#: inputs per reader (the total is what the module docstring promises)
N = {"csv": 1800, "detections": 1400, "scene_gt": 1300, "scene_camera": 1300, "camera": 1300, "ply": 1000,
     "png": 2000}
HOSTILE = [None, True, False, 0, -1, 1, 2 ** 63, -1e308, 1e308, float("nan"), float("inf"), "", "abc", "1e3", [],
           [1], [1, 2, 3], ["a"] * 9, {}, {"a": 1}, [[1, 2], [3]], 0.5]


# ------------------------------------------------------------------------------------------------ mutators
def mutate_bytes(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        op = int(rng.integers(0, 7))
        if not b:
            b = bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
        i = int(rng.integers(0, len(b)))
        if op == 0:  # bit flip
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:  # random byte
            b[i] = int(rng.integers(0, 256))
        elif op == 2:  # truncate
            b = b[:i]
        elif op == 3:  # insert random bytes
            b[i:i] = rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8).tobytes()
        elif op == 4:  # delete a run
            del b[i:i + int(rng.integers(1, 32))]
        elif op == 5:  # duplicate a run
            j = min(len(b), i + int(rng.integers(1, 64)))
            b[i:i] = b[i:j]
        else:  # interesting ASCII
            tok = [b"-1", b"nan", b"1e999", b"\x00", b"\n", b",", b" ", b"\"", b"]", b"{", b"999999999999"][int(rng.integers(0, 11))]
            b[i:i] = tok
    return bytes(b)


def mutate_obj(rng: np.random.Generator, obj, depth: int = 0):
    """A structural mutation: replace / delete / add one node somewhere in a JSON value."""
    if isinstance(obj, dict) and obj and rng.random() < 0.8:
        keys = list(obj)
        k = keys[int(rng.integers(0, len(keys)))]
        r = rng.random()
        out = dict(obj)
        if r < 0.2:
            del out[k]
        elif r < 0.3:
            out[["x", "-1", "1.5", "", "obj_id"][int(rng.integers(0, 5))]] = HOSTILE[int(rng.integers(0, len(HOSTILE)))]
        elif r < 0.65 and depth < 4:
            out[k] = mutate_obj(rng, obj[k], depth + 1)
        else:
            out[k] = HOSTILE[int(rng.integers(0, len(HOSTILE)))]
        return out
    if isinstance(obj, list) and obj and rng.random() < 0.8:
        out = list(obj)
        i = int(rng.integers(0, len(out)))
        r = rng.random()
        if r < 0.2:
            del out[i]
        elif r < 0.3:
            out.append(HOSTILE[int(rng.integers(0, len(HOSTILE)))])
        elif r < 0.65 and depth < 4:
            out[i] = mutate_obj(rng, out[i], depth + 1)
        else:
            out[i] = HOSTILE[int(rng.integers(0, len(HOSTILE)))]
        return out
    return HOSTILE[int(rng.integers(0, len(HOSTILE)))]


def mutate_json(rng: np.random.Generator, obj) -> bytes:
    """Half structural (valid JSON, hostile values), half byte-level (mostly malformed JSON)."""
    if rng.random() < 0.55:
        o = obj
        for _ in range(int(rng.integers(1, 4))):
            o = mutate_obj(rng, o)
        return json.dumps(o).encode()
    return mutate_bytes(rng, json.dumps(obj, indent=1).encode())


# ------------------------------------------------------------------------------------------------ harness
class Tally:
    def __init__(self):
        self.n = self.ok = self.errors = 0
        self.bad: list[str] = []
        self.t0 = time.process_time()  # CPU seconds: the machine is shared with other jobs

    def start(self) -> int:
        return len(self.bad)

    def report(self, start: int) -> str:
        """This test's failures, one per distinct (reader, exception type)."""
        seen, out = set(), []
        for b in self.bad[start:]:
            key = b.split(" for b")[0][:120]
            if key not in seen:
                seen.add(key)
                out.append(b[:400])
        return "\n".join(out[:30])

    def run(self, what: str, fn, data: bytes):
        self.n += 1
        try:
            fn()
            self.ok += 1
        except FloseInputError as exc:
            self.errors += 1
            if "\n" in str(exc):
                self.bad.append(f"{what}: multi-line message {str(exc)!r} for {data[:200]!r}")
        except Exception as exc:  # noqa: BLE001 (the point of the test)
            self.bad.append(f"{what}: {type(exc).__name__}: {exc} for {data[:200]!r}")


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


def _results_seed() -> str:
    R = "1 0 0 0 1 0 0 0 1"
    return ("scene_id,im_id,obj_id,score,R,t,time\n"
            f"0,0,1,0.9,{R},10 20 500,0.5\n0,0,2,0.8,{R},-5 3 800,0.5\n1,3,1,0.1,{R},0 0 300,1.25\n")


def _detections_seed() -> list:
    return [{"scene_id": 0, "image_id": 0, "category_id": 1, "score": 0.9, "bbox": [1, 2, 5, 6], "time": 0.1,
             "segmentation": {"size": [8, 10], "counts": [10, 5, 65]}},
            {"scene_id": 0, "image_id": 1, "category_id": 2, "score": 0.5, "bbox": [0, 0, 3, 3],
             "segmentation": {"size": [8, 10], "counts": "j03500000f0"}},
            {"scene_id": 1, "image_id": 0, "category_id": 2, "score": 0.5, "bbox": [0, 0, 3, 3]}]


def _scene_gt_seed() -> dict:
    R = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    return {"0": [{"obj_id": 1, "cam_R_m2c": R, "cam_t_m2c": [0, 0, 500]},
                  {"obj_id": 2, "cam_R_m2c": R, "cam_t_m2c": [10, 0, 700]}],
            "1": [{"obj_id": 1, "cam_R_m2c": R, "cam_t_m2c": [0, 5, 600]}]}


def _scene_gt_info_seed() -> dict:
    e = {"bbox_obj": [1, 2, 3, 4], "bbox_visib": [1, 2, 3, 4], "px_count_visib": 10, "visib_fract": 0.5}
    return {"0": [e, e], "1": [e]}


def _camera_seed() -> dict:
    return {"cam_K": [572.4, 0.0, 325.3, 0.0, 573.6, 242.0, 0.0, 0.0, 1.0], "depth_scale": 0.1, "width": 640, "height": 480}


def _scene_camera_seed() -> dict:
    return {"0": _camera_seed(), "1": {**_camera_seed(), "depth_scale": 1.0}}


def _ply_seeds() -> list[bytes]:
    ascii_ply = (b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                 b"property uchar red\nproperty uchar green\nproperty uchar blue\n"
                 b"element face 2\nproperty list uchar int vertex_indices\nend_header\n"
                 b"0 0 0 255 0 0\n100 0 0 0 255 0\n0 100 0 0 0 255\n0 0 100 9 9 9\n3 0 1 2\n3 0 2 3\n")
    V = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]], "<f4")
    F = np.zeros(2, dtype=[("n", "u1"), ("i", "<i4", (3,))])
    F["n"], F["i"] = 3, [[0, 1, 2], [0, 2, 3]]
    binary = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
              b"property float z\nelement face 2\nproperty list uchar int vertex_indices\nend_header\n"
              + V.tobytes() + F.tobytes())
    return [ascii_ply, binary]


def _png_seeds() -> list[tuple[str, bytes]]:
    rng = np.random.default_rng(0)
    return [("depth", encode_png(rng.integers(0, 4000, (12, 16)).astype(np.uint16))),
            ("mask", encode_png(rng.random((12, 16)) > 0.5)),
            ("rgb", encode_png(rng.integers(0, 256, (12, 16, 3)).astype(np.uint8))),
            ("rgb", encode_png(rng.integers(0, 256, (12, 16)).astype(np.uint8)))]


@pytest.fixture(scope="module")
def tally():
    return Tally()


def test_fuzz_results_csv(tmp_path, tally):
    start = tally.start()
    rng = np.random.default_rng([SEED, 1])
    seed = _results_seed().encode()
    assert len(read_results_csv(_write(tmp_path / "r.csv", seed))) == 3
    for _ in range(N["csv"]):
        data = mutate_bytes(rng, seed)
        p = _write(tmp_path / "r.csv", data)
        tally.run("read_results_csv", lambda: read_results_csv(p), data)
    assert tally.start() == start, tally.report(start)


def test_fuzz_detections(tmp_path, tally):
    start = tally.start()
    rng = np.random.default_rng([SEED, 2])
    seed = _detections_seed()
    assert sum(len(v) for v in read_detections(_write(tmp_path / "d.json", json.dumps(seed).encode())).values()) == 3
    for _ in range(N["detections"]):
        data = mutate_json(rng, seed)
        p = _write(tmp_path / "d.json", data)
        tally.run("read_detections", lambda: read_detections(p), data)
    assert tally.start() == start, tally.report(start)


def _dataset(tmp: Path) -> Path:
    root = tmp / "ds"
    (root / "models").mkdir(parents=True, exist_ok=True)
    (root / "models" / "models_info.json").write_text(json.dumps({"1": {"diameter": 100.0}, "2": {"diameter": 50.0}}))
    sd = root / "test" / "000000"
    sd.mkdir(parents=True, exist_ok=True)
    (sd / "scene_camera.json").write_text(json.dumps(_scene_camera_seed()))
    (sd / "scene_gt.json").write_text(json.dumps(_scene_gt_seed()))
    (sd / "scene_gt_info.json").write_text(json.dumps(_scene_gt_info_seed()))
    return root


@pytest.mark.parametrize("name", ["scene_gt", "scene_gt_info", "scene_camera"])
def test_fuzz_scene_jsons(tmp_path, tally, name):
    start = tally.start()
    rng = np.random.default_rng([SEED, 3, len(name)])
    root = _dataset(tmp_path)
    seeds = {"scene_gt": _scene_gt_seed(), "scene_gt_info": _scene_gt_info_seed(), "scene_camera": _scene_camera_seed()}
    p = root / "test" / "000000" / f"{name}.json"
    ds = BopDataset(root)
    assert len(ds.scene_gt("test", 0)[0]) == 2 and ds.scene_cameras("test", 0)[1].depth_scale == 1.0
    n = N["scene_camera"] if name == "scene_camera" else N["scene_gt"] // 2 if name == "scene_gt_info" else N["scene_gt"]
    for _ in range(n):
        data = mutate_json(rng, seeds[name])
        _write(p, data)

        def go():
            d = BopDataset(root)
            d.scene_cameras("test", 0) if name == "scene_camera" else d.scene_gt("test", 0)
        tally.run(f"BopDataset {name}.json", go, data)
    assert tally.start() == start, tally.report(start)


def test_fuzz_camera_json(tmp_path, tally):
    start = tally.start()
    rng = np.random.default_rng([SEED, 4])
    seed = _camera_seed()
    assert read_camera(_write(tmp_path / "camera.json", json.dumps(seed).encode())).depth_scale == 0.1
    for k in range(N["camera"]):
        data = mutate_json(rng, seed)
        if k % 2:
            p = _write(tmp_path / "camera.json", data)
            tally.run("read_camera", lambda: read_camera(p), data)
        else:
            try:
                obj = json.loads(data)
            except (json.JSONDecodeError, UnicodeDecodeError):
                obj = data.decode("latin-1")
            tally.run("parse_camera", lambda: parse_camera(obj, "camera.json"), data)
    assert tally.start() == start, tally.report(start)


def test_fuzz_ply(tmp_path, tally):
    start = tally.start()
    rng = np.random.default_rng([SEED, 5])
    seeds = _ply_seeds()
    for s in seeds:
        assert len(load_mesh(_write(tmp_path / "m.ply", s)).faces) == 2
    for k in range(N["ply"]):
        s = seeds[k % 2]
        head = s.index(b"end_header\n") + len(b"end_header\n")
        # mostly the header (where the parser's decisions are), sometimes the body
        data = (mutate_bytes(rng, s[:head]) + s[head:]) if rng.random() < 0.7 else mutate_bytes(rng, s)
        p = _write(tmp_path / "m.ply", data)

        def go():
            m = load_mesh(p)
            assert np.isfinite(m.vertices).all() and m.faces.max() < len(m.vertices) and m.faces.min() >= 0
        tally.run("load_mesh", go, data)
    assert tally.start() == start, tally.report(start)


def test_fuzz_png(tmp_path, tally):
    start = tally.start()
    rng = np.random.default_rng([SEED, 6])
    seeds = _png_seeds()
    readers = {"depth": lambda p: read_depth(p, 0.1), "mask": lambda p: read_mask(p, (12, 16)), "rgb": read_rgb}
    for kind, s in seeds:
        readers[kind](_write(tmp_path / "i.png", s))
    for k in range(N["png"]):
        kind, s = seeds[k % len(seeds)]
        data = mutate_bytes(rng, s)
        p = _write(tmp_path / "i.png", data)
        # every reader on every mutation kind: a mask PNG given to read_depth is a user mistake too
        fn = list(readers.values())[int(rng.integers(0, 3))]
        tally.run(f"read_{kind}", lambda: fn(p), data)
    assert tally.start() == start, tally.report(start)


def test_fuzz_total(tally):
    """Runs last (module order): the promised count, in time, with no non-FloseInputError exception."""
    assert tally.n >= 10_000, tally.n
    assert not tally.bad
    assert time.process_time() - tally.t0 < 60.0
    print(f"fuzzed {tally.n} inputs: {tally.ok} parsed, {tally.errors} one-line FloseInputError, 0 other exceptions")
