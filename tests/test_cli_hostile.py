"""Hostile CLI table: bad flag values, missing / truncated / wrong-unit files, for every command.

Each case runs ``flose.cli.main([...])`` in-process and asserts the exit code, that no traceback is printed, that
an exit-2 error is one line ``error: ...`` and that the output names the file or flag at fault (or, for a dataset
run, that the item is flagged: exit 5 with the reason in ``FILE.csv.skipped.jsonl``). The inputs are a 160x120
synthetic dataset (made once), an example folder written from it, and a tiny trained run (a few seconds, only
for the cases that need a model). Counted in docs/reliability.md.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import torch

from flose.cli import main
from flose.config import FloseConfig
from flose.inference.example import write_example
from flose.io.bop import BopDataset
from flose.io.results import write_results_csv
from flose.io.files import write_png
from flose.synth import SynthConfig, generate_dataset
from flose.training import train
from flose.types import Estimate


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    ds = root / "ds"
    generate_dataset(ds, scenes=1, images_per_scene=2, seed=0, splits=("train_pbr", "test"),
                     config=SynthConfig(width=160, height=120), progress=False)
    ex = write_example(ds, "test", 0, 0, root / "ex")
    bop = BopDataset(ds)
    ests = [Estimate(t.scene_id, t.im_id, t.obj_id, 1.0, g.R, g.t, 0.5)
            for t in bop.targets("test") for g in bop.scene_gt("test", t.scene_id)[t.im_id] if g.obj_id == t.obj_id]
    write_results_csv(root / "gt.csv", ests)
    return {"root": root, "ds": ds, "ex": ex, "csv": root / "gt.csv"}


@pytest.fixture(scope="module")
def run(base):
    """A tiny trained run on the dataset's objects (only built when a case needs a model)."""
    r = base["root"] / "run"
    torch.manual_seed(0)
    train(FloseConfig.preset_config("tiny"), base["ds"], "train_pbr", r, progress=False)
    return r


# ------------------------------------------------------------------------------------------------ mutations
def jedit(rel: str, fn: Callable) -> Callable:
    """Edit a JSON file in place (relative to the dataset copy DS or example copy EX: 'DS/...' / 'EX/...'); fn
    mutates the loaded object (its return value is ignored)."""
    def go(ctx):
        p = ctx.path(rel)
        d = json.loads(p.read_text())
        fn(d)
        p.write_text(json.dumps(d))
    return go


def truncate(rel: str, keep: float = 0.5) -> Callable:
    def go(ctx):
        p = ctx.path(rel)
        b = p.read_bytes()
        p.write_bytes(b[: int(len(b) * keep)])
    return go


def write(rel: str, data: bytes | str) -> Callable:
    def go(ctx):
        p = ctx.path(rel)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data.encode() if isinstance(data, str) else data)
    return go


def remove(rel: str) -> Callable:
    def go(ctx):
        p = ctx.path(rel)
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return go


def png(rel: str, fn: Callable) -> Callable:
    """Replace an image by fn(ctx) (an array written as PNG)."""
    def go(ctx):
        write_png(ctx.path(rel), fn(ctx))
    return go


def both(*fns) -> Callable:
    def go(ctx):
        for f in fns:
            f(ctx)
    return go


def cams(fn):
    """Edit every entry of the copy's scene_camera.json."""
    return jedit("DS/test/000000/scene_camera.json", lambda d: [fn(e) for e in d.values()])


def set_all(key, fac=None, value=None):
    def f(e):
        e[key] = e[key] * fac if fac is not None else value
    return f


def models_info(fn):
    return jedit("DS/models/models_info.json", lambda d: [fn(e) for e in d.values()])


def csv_edit(fn):
    """Rewrite the copy of the GT results CSV (CSV) line by line: fn(lines) -> lines."""
    def go(ctx):
        p = ctx.path("CSV")
        p.write_text("\n".join(fn(p.read_text().splitlines())) + "\n")
    return go


def _row(i, col, value):
    def f(lines):
        parts = lines[i].split(",")
        parts[col] = value
        lines[i] = ",".join(parts)
        return lines
    return f


def _dets(score="0.9", bbox="[10, 10, 20, 20]"):
    return f'[{{"scene_id": 0, "image_id": 0, "category_id": 1, "score": {score}, "bbox": {bbox}}}]'


def _mesh_in_metres(ctx):
    import trimesh

    p = ctx.path("EX/model.ply")
    m = trimesh.load(str(p), process=False, force="mesh")
    m.vertices = m.vertices / 1000.0
    m.export(str(p))


def _empty_mask_visib(ctx):
    for p in sorted(ctx.path("DS/test/000000/mask_visib").glob("000000_*.png")):
        write_png(p, np.zeros((120, 160), np.uint8))


# ------------------------------------------------------------------------------------------------ the table
@dataclass
class Case:
    id: str
    argv: list[str]
    rc: int
    needles: tuple[str, ...] = ()
    setup: Callable | None = None
    model: bool = False  # needs the tiny trained run
    usage: bool = False  # a click usage error (its own multi-line message)


PI = ["predict", "--input", "EX", "--out", "TMP/out", "--preset", "paper"]  # predict --input on the example copy
PD = ["predict", "--dataset", "DS", "--out", "TMP/r.csv", "--preset", "paper"]
EV = ["evaluate", "--dataset", "DS", "--results", "CSV"]
SH = ["show", "--dataset", "DS", "--scene", "0", "--image", "0", "--out", "TMP/s.png"]
SY = ["synth", "--out", "TMP/syn", "--scenes", "1", "--images-per-scene", "1", "--splits", "test"]
TR = ["train", "--dataset", "DS", "--split", "train_pbr", "--out", "TMP/run", "--preset", "tiny"]
DE = ["demo", "--out", "TMP/demo"]
CUDA = torch.cuda.is_available()

CASES = [
    # ---- predict --input: flags
    Case("pi-steps-0", PI + ["--steps", "0"], 2, ("steps",)),
    Case("pi-solver-foo", PI + ["--solver", "foo"], 2, ("solver", "foo")),
    Case("pi-threads-neg", PI + ["--threads", "-1"], 2, ("threads",)),
    Case("pi-device-foo", PI + ["--device", "foo"], 2, ("device", "foo")),
    *([] if CUDA else [Case("pi-device-cuda", PI + ["--device", "cuda"], 2, ("cuda", "--device"))]),
    Case("pi-preset-foo", ["predict", "--input", "EX", "--out", "TMP/out", "--preset", "foo"], 2, ("preset", "foo")),
    Case("pi-hypotheses-0", PI + ["--hypotheses", "0"], 2, ("hypotheses",)),
    Case("pi-points-8", PI + ["--points", "8"], 2, ("points",)),
    Case("pi-select-best", PI + ["--select", "best"], 2, ("select", "best")),
    Case("pi-refine-neg", PI + ["--refine", "-1"], 2, ("refine",)),
    Case("pi-steps-abc", PI + ["--steps", "abc"], 2, ("--steps",), usage=True),
    Case("pi-both-sources", PI + ["--dataset", "DS"], 2, ("--dataset", "--input")),
    Case("pi-no-source", ["predict", "--out", "TMP/out"], 2, ("--dataset", "--input")),
    Case("pi-checkpoint-missing", PI + ["--checkpoint", "TMP/nope"], 2, ("nope", "checkpoint")),
    Case("pi-checkpoint-truncated", PI + ["--checkpoint", "TMP/ck"], 2, ("config.json",),
         setup=write("TMP/ck/config.json", '{"preset": "cp')),
    # ---- predict --input: files
    Case("pi-input-missing", ["predict", "--input", "TMP/none", "--out", "TMP/out"], 2, ("none", "not found")),
    Case("pi-camera-missing", PI, 2, ("camera.json",), setup=remove("EX/camera.json")),
    Case("pi-camera-truncated", PI, 2, ("camera.json", "malformed"), setup=truncate("EX/camera.json")),
    Case("pi-camera-depth-scale-0", PI, 2, ("camera.json", "depth_scale"),
         setup=jedit("EX/camera.json", lambda d: d.update(depth_scale=0))),
    Case("pi-camera-K-8", PI, 2, ("camera.json", "cam_K"), setup=jedit("EX/camera.json", lambda d: d["cam_K"].pop())),
    Case("pi-camera-K-nan", PI, 2, ("camera.json", "NaN"),
         setup=write("EX/camera.json", '{"cam_K": [NaN, 0, 80, 0, 100, 60, 0, 0, 1], "depth_scale": 1}')),
    Case("pi-depth-missing", PI, 2, ("depth.png", "not found"), setup=remove("EX/depth.png")),
    Case("pi-depth-garbage", PI, 2, ("depth.png",), setup=write("EX/depth.png", b"\x89PNG\r\n\x1a\ngarbage")),
    Case("pi-depth-8bit", PI, 2, ("depth.png", "16-bit"), setup=png("EX/depth.png", lambda c: np.full((120, 160), 9, np.uint8))),
    Case("pi-depth-metres", PI, 2, ("depth.png", "metres"),
         setup=jedit("EX/camera.json", lambda d: d.update(depth_scale=d["depth_scale"] / 1000))),
    Case("pi-rgb-other-size", PI, 2, ("rgb.png",), setup=png("EX/rgb.png", lambda c: np.zeros((60, 80, 3), np.uint8))),
    Case("pi-rgb-garbage", PI, 2, ("rgb.png",), setup=write("EX/rgb.png", b"not an image")),
    Case("pi-mask-empty", PI, 2, ("mask.png", "empty"), setup=png("EX/mask.png", lambda c: np.zeros((120, 160), np.uint8))),
    Case("pi-mask-other-size", PI, 2, ("mask.png", "shape"), setup=png("EX/mask.png", lambda c: np.full((60, 80), 255, np.uint8))),
    Case("pi-mask-truncated", PI, 2, ("mask.png",), setup=truncate("EX/mask.png", 0.3)),
    Case("pi-no-mask-no-box", PI, 2, ("mask.png",), setup=remove("EX/mask.png")),
    Case("pi-box-short", PI, 2, ("inputs.json", "box"), setup=both(remove("EX/mask.png"), write("EX/inputs.json", '{"box": [1, 2]}'))),
    Case("pi-box-strings", PI, 2, ("inputs.json", "box"),
         setup=both(remove("EX/mask.png"), write("EX/inputs.json", '{"box": ["a", "b", "c", "d"]}'))),
    Case("pi-box-negative", PI, 2, ("inputs.json", "box"),
         setup=both(remove("EX/mask.png"), write("EX/inputs.json", '{"box": [10, 10, -5, 20]}'))),
    Case("pi-inputs-list", PI, 2, ("inputs.json",), setup=both(remove("EX/mask.png"), write("EX/inputs.json", "[1, 2, 3, 4]"))),
    Case("pi-model-missing", PI, 2, ("model.ply",), setup=remove("EX/model.ply")),
    Case("pi-model-garbage", PI, 2, ("model.ply",), setup=write("EX/model.ply", "ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")),
    Case("pi-mesh-metres", PI, 2, ("model.ply", "metres"), setup=_mesh_in_metres),
    Case("pi-diameter-abc", PI, 2, ("object.json", "diameter", "abc"), setup=jedit("EX/object.json", lambda d: d.update(diameter="abc"))),
    Case("pi-diameter-neg", PI, 2, ("object.json", "diameter"), setup=jedit("EX/object.json", lambda d: d.update(diameter=-3))),
    Case("pi-diameter-metres", PI, 2, ("object.json", "metres"),
         setup=jedit("EX/object.json", lambda d: d.update(diameter=d["diameter"] / 1000))),
    Case("pi-diameter-3x", PI, 2, ("object.json", "disagrees"),
         setup=jedit("EX/object.json", lambda d: d.update(diameter=d["diameter"] * 3))),
    Case("pi-object-truncated", PI, 2, ("object.json", "malformed"), setup=truncate("EX/object.json")),
    Case("pi-object-list", PI, 2, ("object.json",), setup=write("EX/object.json", "[1]")),
    Case("pi-obj-id-x", PI, 2, ("object.json", "obj_id"), setup=jedit("EX/object.json", lambda d: d.update(obj_id="x"))),
    Case("pi-out-is-file", ["predict", "--input", "EX", "--out", "TMP/f.txt"], 2, ("f.txt", "file"),
         setup=write("TMP/f.txt", "x")),
    Case("pi-out-under-file", ["predict", "--input", "EX", "--out", "TMP/f.txt/out"], 2, ("f.txt",),
         setup=write("TMP/f.txt", "x")),
    Case("pi-depth-scale-10x", PI + ["--checkpoint", "RUN"], 4, ("FAILED", "depth_scale or diameter units"),
         setup=jedit("EX/camera.json", lambda d: d.update(depth_scale=d["depth_scale"] * 10)), model=True),
    Case("pi-depth-scale-0.1x", PI + ["--checkpoint", "RUN"], 4, ("FAILED", "depth_scale or diameter units"),
         setup=jedit("EX/camera.json", lambda d: d.update(depth_scale=d["depth_scale"] / 10)), model=True),
    # ---- predict --dataset
    Case("pd-dataset-missing", ["predict", "--dataset", "TMP/none", "--out", "TMP/r.csv"], 2, ("none", "not found")),
    Case("pd-split-missing", PD + ["--split", "val"], 2, ("val", "split")),
    Case("pd-max-images-0", PD + ["--max-images", "0"], 2, ("--max-images",)),
    Case("pd-max-images-neg", PD + ["--max-images", "-1"], 2, ("--max-images",)),
    Case("pd-out-is-dir", ["predict", "--dataset", "DS", "--out", "TMP"], 2, ("folder",)),
    Case("pd-out-under-file", ["predict", "--dataset", "DS", "--out", "TMP/f.txt/r.csv"], 2, ("f.txt",),
         setup=write("TMP/f.txt", "x")),
    Case("pd-targets-misspelt", PD + ["--targets", "test_targets_bop91.json"], 2, ("test_targets_bop91.json", "not found")),
    Case("pd-masks-foo", PD + ["--masks", "foo"], 2, ("--masks", "foo")),
    Case("pd-masks-detections-alone", PD + ["--masks", "detections"], 2, ("--detections",)),
    Case("pd-detections-missing", PD + ["--detections", "TMP/d.json"], 2, ("d.json", "not found")),
    Case("pd-detections-truncated", PD + ["--detections", "TMP/d.json"], 2, ("d.json", "malformed"),
         setup=write("TMP/d.json", _dets()[:30])),
    Case("pd-detections-nan-score", PD + ["--detections", "TMP/d.json"], 2, ("d.json", "score"),
         setup=write("TMP/d.json", _dets(score="NaN"))),
    Case("pd-detections-bad-bbox", PD + ["--detections", "TMP/d.json"], 2, ("d.json", "bbox"),
         setup=write("TMP/d.json", _dets(bbox="[1, 2]"))),
    Case("pd-detections-bad-rle", PD + ["--detections", "TMP/d.json"], 2, ("d.json", "segmentation"),
         setup=write("TMP/d.json", '[{"scene_id": 0, "image_id": 0, "category_id": 1, "bbox": [1,1,5,5], '
                                   '"segmentation": {"size": [120, 160], "counts": 7}}]')),
    Case("pd-diameter-abc", PD, 2, ("models_info.json", "diameter"), setup=models_info(set_all("diameter", value="abc"))),
    Case("pd-models-info-truncated", PD, 2, ("models_info.json", "malformed"), setup=truncate("DS/models/models_info.json")),
    Case("pd-depth-scale-10x", PD + ["--checkpoint", "RUN", "--max-images", "1"], 5, ("depth_scale or diameter units",),
         setup=cams(set_all("depth_scale", 10.0)), model=True),
    Case("pd-depth-scale-0.1x", PD + ["--checkpoint", "RUN", "--max-images", "1"], 5, ("depth_scale or diameter units",),
         setup=cams(set_all("depth_scale", 0.1)), model=True),
    Case("pd-scene-camera-truncated", PD + ["--checkpoint", "RUN", "--max-images", "1"], 5, ("scene_camera.json",),
         setup=truncate("DS/test/000000/scene_camera.json"), model=True),
    Case("pd-empty-masks", PD + ["--checkpoint", "RUN", "--max-images", "1"], 5, ("empty visible mask",),
         setup=_empty_mask_visib, model=True),
    Case("pd-depth-garbage", PD + ["--checkpoint", "RUN", "--max-images", "1"], 5, ("000000.png",),
         setup=write("DS/test/000000/depth/000000.png", b"junk"), model=True),
    # ---- evaluate
    Case("ev-dataset-missing", ["evaluate", "--dataset", "TMP/none", "--results", "CSV"], 2, ("none", "not found")),
    Case("ev-results-missing", ["evaluate", "--dataset", "DS", "--results", "TMP/x.csv"], 2, ("x.csv", "not found")),
    Case("ev-results-empty", EV, 2, ("empty",), setup=write("CSV", "")),
    Case("ev-results-header", EV, 2, ("header",), setup=csv_edit(lambda ls: ["a,b,c"] + ls[1:])),
    Case("ev-results-short-row", EV, 2, ("line 2", "columns"), setup=csv_edit(lambda ls: ls[:1] + [ls[1][:20]] + ls[2:])),
    Case("ev-results-nan", EV, 2, ("NaN",), setup=csv_edit(_row(1, 3, "nan"))),
    Case("ev-results-not-rotation", EV, 2, ("rotation",), setup=csv_edit(_row(1, 4, "1 0 0 0 1 0 0 0 2"))),
    Case("ev-results-id-float", EV, 2, ("integers",), setup=csv_edit(_row(1, 0, "0.5"))),
    Case("ev-results-times", EV, 2, ("times",), setup=csv_edit(_row(1, 6, "9.0"))),
    Case("ev-split-missing", EV + ["--split", "val"], 2, ("val",)),
    Case("ev-targets-misspelt", EV + ["--targets", "test_targets_bop91.json"], 2, ("test_targets_bop91.json", "not found")),
    Case("ev-out-is-dir", EV + ["--out", "TMP"], 2, ("folder",)),
    Case("ev-scene-gt-truncated", EV, 2, ("scene_gt.json", "malformed"), setup=truncate("DS/test/000000/scene_gt.json")),
    # ---- check (problems are reported, exit 1; bad flags exit 2)
    Case("ck-dataset-missing", ["check", "TMP/none"], 1, ("none", "not found")),
    Case("ck-max-images-neg", ["check", "DS", "--max-images", "-1"], 2, ("--max-images",)),
    Case("ck-split-missing", ["check", "DS", "--split", "val"], 1, ("val",)),
    Case("ck-results-missing", ["check", "DS", "--split", "test", "--results", "TMP/x.csv"], 1, ("x.csv",)),
    Case("ck-scene-gt-truncated", ["check", "DS"], 1, ("scene_gt.json",), setup=truncate("DS/test/000000/scene_gt.json")),
    Case("ck-diameter-abc", ["check", "DS"], 1, ("models_info.json", "abc"), setup=models_info(set_all("diameter", value="abc"))),
    Case("ck-diameter-metres", ["check", "DS"], 1, ("models_info.json", "metres"), setup=models_info(set_all("diameter", 0.001))),
    Case("ck-depth-scale-10x", ["check", "DS"], 1, ("scene_camera.json", "depth_scale"), setup=cams(set_all("depth_scale", 10.0))),
    Case("ck-depth-scale-0.1x", ["check", "DS"], 1, ("scene_camera.json", "depth_scale"), setup=cams(set_all("depth_scale", 0.1))),
    Case("ck-ply-garbage", ["check", "DS"], 1, ("obj_000001.ply",), setup=write("DS/models/obj_000001.ply", "ply\n")),
    Case("ck-mask-other-size", ["check", "DS"], 1, ("mask_visib",),
         setup=png("DS/test/000000/mask_visib/000000_000000.png", lambda c: np.full((60, 80), 255, np.uint8))),
    # ---- show
    Case("sh-out-is-dir", SH[:-1] + ["TMP"], 2, ("folder",)),
    Case("sh-out-under-file", SH[:-1] + ["TMP/f.txt/s.png"], 2, ("f.txt",), setup=write("TMP/f.txt", "x")),
    Case("sh-scene-99", ["show", "--dataset", "DS", "--scene", "99", "--image", "0", "--out", "TMP/s.png"], 2, ("scene 99",)),
    Case("sh-image-99", ["show", "--dataset", "DS", "--scene", "0", "--image", "99", "--out", "TMP/s.png"], 2, ("image 99",)),
    Case("sh-results-truncated", SH + ["--results", "CSV"], 2, ("line",), setup=csv_edit(lambda ls: ls[:1] + [ls[1][:25]])),
    Case("sh-dataset-missing", ["show", "--dataset", "TMP/none", "--scene", "0", "--image", "0", "--out", "TMP/s.png"], 2, ("none",)),
    # ---- synth
    Case("sy-width-20000", SY + ["--width", "20000"], 2, ("--width", "20000")),
    Case("sy-height-0", SY + ["--height", "0"], 2, ("--height",)),
    Case("sy-scenes-0", SY + ["--scenes", "0"], 2, ("--scenes",)),
    Case("sy-images-neg", SY + ["--images-per-scene", "-1"], 2, ("--images-per-scene",)),
    Case("sy-splits-empty", SY + ["--splits", ","], 2, ("--splits",)),
    Case("sy-models-missing", SY + ["--models", "TMP/none"], 2, ("none", "models")),
    Case("sy-out-is-file", ["synth", "--out", "TMP/f.txt", "--width", "64", "--height", "48"], 2, ("f.txt", "file"),
         setup=write("TMP/f.txt", "x")),
    Case("sy-width-abc", SY + ["--width", "abc"], 2, ("--width",), usage=True),
    # ---- train
    Case("tr-batch-size-0", TR + ["--batch-size", "0"], 2, ("--batch-size",)),
    Case("tr-steps-flow-neg", TR + ["--steps-flow", "-5"], 2, ("--steps-flow",)),
    Case("tr-micro-batch-0", TR + ["--micro-batch", "0"], 2, ("--micro-batch",)),
    Case("tr-threads-0", TR + ["--threads", "0"], 2, ("--threads",)),
    Case("tr-init-missing", TR + ["--init", "TMP/none"], 2, ("none", "--init")),
    Case("tr-phase-flow-no-encoder", TR + ["--phase", "flow"], 2, ("encoder.safetensors", "--phase flow")),
    Case("tr-phase-foo", TR + ["--phase", "foo"], 2, ("--phase", "foo")),
    Case("tr-resume-no-state", TR + ["--resume"], 2, ("--resume",)),
    Case("tr-max-minutes-neg", TR + ["--max-minutes", "-1"], 2, ("--max-minutes",)),
    Case("tr-existing-run", TR, 2, ("run", "--resume", "--overwrite"), setup=write("TMP/run/config.json", "{}")),
    Case("tr-preset-foo", TR[:-1] + ["foo"], 2, ("--preset", "foo")),
    Case("tr-amp-foo", TR + ["--amp", "fp8"], 2, ("--amp",)),
    Case("tr-points-8", TR + ["--points", "8"], 2, ("--points",)),
    Case("tr-match-weight-neg", TR + ["--match-weight", "-1"], 2, ("--match-weight",)),
    Case("tr-device-foo", TR + ["--device", "foo"], 2, ("--device", "foo")),
    *([] if CUDA else [Case("tr-device-cuda", TR + ["--device", "cuda"], 2, ("--device", "CUDA"))]),
    Case("tr-dataset-missing", ["train", "--dataset", "TMP/none", "--out", "TMP/run"], 2, ("none",)),
    Case("tr-split-missing", ["train", "--dataset", "DS", "--split", "val", "--out", "TMP/run"], 2, ("val",)),
    Case("tr-out-under-file", ["train", "--dataset", "DS", "--out", "TMP/f.txt/run"], 2, ("f.txt",),
         setup=write("TMP/f.txt", "x")),
    # ---- demo
    Case("de-scenes-0", DE + ["--scenes", "0"], 2, ("--scenes",)),
    Case("de-images-0", DE + ["--images-per-scene", "0"], 2, ("--images-per-scene",)),
    Case("de-preset-foo", DE + ["--preset", "foo"], 2, ("preset", "foo")),
    Case("de-steps-0", DE + ["--steps", "0"], 2, ("steps",)),
    Case("de-device-foo", DE + ["--device", "foo"], 2, ("--device", "foo")),
    Case("de-checkpoint-missing", DE + ["--checkpoint", "TMP/none"], 2, ("none", "checkpoint")),
    Case("de-real-missing", DE + ["--real", "TMP/none"], 2, ("none", "--real")),
    Case("de-out-is-file", ["demo", "--out", "TMP/f.txt"], 2, ("f.txt", "file"), setup=write("TMP/f.txt", "x")),
    # ---- export
    Case("ex-run-missing", ["export", "--run", "TMP/none", "--out", "TMP/exp"], 2, ("none", "config.json")),
]


class Ctx:
    """Paths of one case: DS / EX / CSV are copies (made on first use), TMP the case's folder, RUN the tiny run."""

    def __init__(self, base, tmp: Path, run: Path | None):
        self.base, self.tmp, self.run, self._made = base, tmp, run, {}

    def root(self, key: str) -> Path:
        if key == "TMP":
            return self.tmp
        if key == "RUN":
            return self.run
        if key not in self._made:
            src = {"DS": self.base["ds"], "EX": self.base["ex"], "CSV": self.base["csv"]}[key]
            dst = self.tmp / ("_" + key.lower() + (".csv" if key == "CSV" else ""))
            shutil.copytree(src, dst) if src.is_dir() else shutil.copyfile(src, dst)
            self._made[key] = dst
        return self._made[key]

    def path(self, rel: str) -> Path:
        head, _, tail = rel.partition("/")
        return self.root(head) / tail if tail else self.root(head)

    def arg(self, a: str) -> str:
        head = a.partition("/")[0]
        return str(self.path(a)) if head in ("DS", "EX", "CSV", "TMP", "RUN") else a


def test_the_table_is_big_enough():
    assert len(CASES) >= 60
    assert len({c.id for c in CASES}) == len(CASES)
    commands = {c.argv[0] + (" " + c.argv[1] if c.argv[0] == "predict" else "") for c in CASES}
    assert {"predict --input", "predict --dataset", "evaluate", "check", "show", "synth", "train", "demo"} <= commands


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_hostile(case: Case, base, request, tmp_path, capsys):
    ctx = Ctx(base, tmp_path, request.getfixturevalue("run") if case.model else None)
    if case.setup is not None:
        case.setup(ctx)
    argv = [ctx.arg(a) for a in case.argv]
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    text = out + err
    assert "Traceback" not in text, text
    assert rc == case.rc, f"exit {rc}, expected {case.rc}: {text[-2000:]}"
    if case.rc == 2 and not case.usage:
        lines = [x for x in err.splitlines() if x.strip() and "%|" not in x]  # progress bars are not messages
        assert len(lines) == 1 and lines[0].startswith("error: "), err
    if case.rc == 5:  # flagged: the reason is in the skipped list
        skipped = Path(argv[argv.index("--out") + 1] + ".skipped.jsonl")
        text += skipped.read_text()
    for n in case.needles:
        assert n.lower() in text.lower(), f"{n!r} not in: {text[-2000:]}"
