"""Dataset output: the files of a synthetic BOP dataset, each written atomically.

Layout (``docs/bop_datasets_format.md`` of the BOP toolkit)::

    OUT/camera.json  OUT/test_targets_bop19.json  OUT/synth_config.json
    OUT/models/obj_XXXXXX.ply + models_info.json
    OUT/SPLIT/SCENE/scene_camera.json  scene_gt.json  scene_gt_info.json
                    rgb/IMID.jpg (train*) | .png (others)   depth/IMID.png (uint16)
                    mask/IMID_GTID.png  mask_visib/IMID_GTID.png

Images are encoded and written by :class:`Writer` on background threads; a scene's JSON files are written after
its images are on disk (:meth:`Writer.wait`), so a scene with annotations always has its images.
"""

from __future__ import annotations

import dataclasses
import io
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from flose.errors import FloseInputError
from flose.io.files import atomic_write_bytes, encode_png, write_json
from flose.synth.config import SynthConfig
from flose.types import Camera

__all__ = ["Writer", "bop19_targets", "prepare_output", "write_camera", "write_image", "write_scene_annotations",
           "write_synth_config"]


def _jpg_bytes(img: np.ndarray, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


class Writer:
    """Encodes and writes image files (atomically) on background threads; errors surface in :meth:`wait`."""

    def __init__(self, threads: int = 2, max_pending: int = 64):
        self.pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="flose-synth-write")
        self.pending: list = []
        self.max_pending = max_pending

    def _done(self, keep: int) -> None:
        while len(self.pending) > keep:
            self.pending.pop(0).result()

    def png(self, path: Path, img: np.ndarray) -> None:
        self.pending.append(self.pool.submit(lambda: atomic_write_bytes(path, encode_png(img, 1))))
        self._done(self.max_pending)

    def jpg(self, path: Path, img: np.ndarray, quality: int) -> None:
        self.pending.append(self.pool.submit(lambda: atomic_write_bytes(path, _jpg_bytes(img, quality))))
        self._done(self.max_pending)

    def wait(self) -> None:
        self._done(0)

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self.pool.shutdown(wait=True, cancel_futures=True)


def prepare_output(out: Path, splits: list[str], overwrite: bool) -> None:
    """Create ``out``; a split folder that exists and is not empty is an error (old scenes would mix with the
    new ones) unless ``overwrite``, which deletes it first."""
    if out.exists() and not out.is_dir():
        raise FloseInputError(out, "output path is a file", "pass a folder for the dataset")
    for split in splits:
        sd = out / split
        if sd.exists() and (not sd.is_dir() or any(sd.iterdir())):
            if not overwrite:
                raise FloseInputError(sd, "split folder exists and is not empty",
                                      "choose a new output folder, delete it, or pass overwrite=True (--overwrite)")
            if sd.is_dir():
                shutil.rmtree(sd)
            else:
                sd.unlink()
    out.mkdir(parents=True, exist_ok=True)


def write_camera(out: Path, cfg: SynthConfig) -> None:
    """``camera.json``: the intrinsics shared by every image of the dataset."""
    cam = Camera(K=cfg.intrinsics(), width=int(cfg.width), height=int(cfg.height), depth_scale=float(cfg.depth_scale))
    write_json(out / "camera.json", {"cx": cam.cx, "cy": cam.cy, "depth_scale": cam.depth_scale, "fx": cam.fx,
                                     "fy": cam.fy, "height": cam.height, "width": cam.width})


def write_synth_config(out: Path, cfg: SynthConfig, models: str, scenes: int, images_per_scene: int,
                       splits: list[str]) -> None:
    """``synth_config.json``: everything needed to generate the same dataset again (``models``: "builtin" or the
    models folder as given)."""
    cfg_json = dataclasses.asdict(cfg)
    cfg_json["K"] = cfg.intrinsics().tolist()
    write_json(out / "synth_config.json", {"generator": "flose.synth", "config": cfg_json, "models": models,
                                           "scenes": int(scenes), "images_per_scene": int(images_per_scene),
                                           "splits": splits})


def write_image(writer: Writer, scene_dir: Path, im_id: int, rgb: np.ndarray, depth: np.ndarray, masks: list,
                jpg_quality: int | None) -> None:
    """Queue one image's files: ``rgb`` (JPEG when ``jpg_quality`` is given, else PNG), ``depth`` and the
    ``(mask, mask_visib)`` pair of every annotated instance, in annotation order."""
    name = f"{im_id:06d}"
    if jpg_quality is not None:
        writer.jpg(scene_dir / "rgb" / f"{name}.jpg", rgb, jpg_quality)
    else:
        writer.png(scene_dir / "rgb" / f"{name}.png", rgb)
    writer.png(scene_dir / "depth" / f"{name}.png", depth)
    for gi, (m, mv) in enumerate(masks):
        writer.png(scene_dir / "mask" / f"{name}_{gi:06d}.png", m)
        writer.png(scene_dir / "mask_visib" / f"{name}_{gi:06d}.png", mv)


def write_scene_annotations(scene_dir: Path, cams: dict, gts: dict, infos: dict) -> None:
    """A scene's ``scene_camera.json``, ``scene_gt.json`` and ``scene_gt_info.json`` (keys: image ids)."""
    write_json(scene_dir / "scene_camera.json", cams)
    write_json(scene_dir / "scene_gt.json", gts)
    write_json(scene_dir / "scene_gt_info.json", infos)


def bop19_targets(scene_id: int, im_id: int, gts: list, infos: list, min_visib_fract: float) -> list[dict]:
    """``test_targets_bop19.json`` entries of one image: per object id, the instances at least
    ``min_visib_fract`` visible (objects with none are not listed)."""
    cnt: dict[int, int] = {}
    for g, inf in zip(gts, infos):
        if inf["visib_fract"] >= min_visib_fract:
            cnt[g["obj_id"]] = cnt.get(g["obj_id"], 0) + 1
    return [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id} for o, c in sorted(cnt.items())]
