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
import json
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from flose.errors import FloseInputError
from flose.io.files import atomic_write_bytes, encode_png, write_json
from flose.synth.config import SynthConfig
from flose.types import Camera

__all__ = ["Writer", "bop19_targets", "check_resumable", "finished_scene", "prepare_output", "write_camera", "write_image", "write_scene_annotations",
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
        # no fsync for images: a crash can only lose a scene without annotations, which a resumed run redoes
        self.pending.append(self.pool.submit(lambda: atomic_write_bytes(path, encode_png(img, 1), fsync=False)))
        self._done(self.max_pending)

    def jpg(self, path: Path, img: np.ndarray, quality: int) -> None:
        self.pending.append(self.pool.submit(lambda: atomic_write_bytes(path, _jpg_bytes(img, quality), fsync=False)))
        self._done(self.max_pending)

    def wait(self) -> None:
        self._done(0)

    def close(self) -> None:
        try:
            self.wait()
        finally:
            self.pool.shutdown(wait=True, cancel_futures=True)


def prepare_output(out: Path, splits: list[str], overwrite: bool, resume: bool = False) -> None:
    """Create ``out``; a split folder that exists and is not empty is an error (old scenes would mix with the
    new ones) unless ``overwrite``, which deletes it first, or ``resume`` (kept: finished scenes are skipped)."""
    if out.exists() and not out.is_dir():
        raise FloseInputError(out, "output path is a file", "pass a folder for the dataset")
    for split in splits if not resume else []:
        sd = out / split
        if sd.exists() and (not sd.is_dir() or any(sd.iterdir())):
            if not overwrite:
                raise FloseInputError(sd, "split folder exists and is not empty",
                                      "pass --resume to continue an interrupted run, --overwrite to replace it, or "
                                      "choose a new output folder")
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


def _synth_config(cfg: SynthConfig, models: str, scenes: int, images_per_scene: int, splits: list[str]) -> dict:
    cfg_json = dataclasses.asdict(cfg)
    cfg_json["K"] = cfg.intrinsics().tolist()
    return {"generator": "flose.synth", "config": cfg_json, "models": models, "scenes": int(scenes),
            "images_per_scene": int(images_per_scene), "splits": list(splits)}


def write_synth_config(out: Path, cfg: SynthConfig, models: str, scenes: int, images_per_scene: int,
                       splits: list[str]) -> None:
    """``synth_config.json``: everything needed to generate the same dataset again (``models``: "builtin" or the
    models folder as given)."""
    write_json(out / "synth_config.json", _synth_config(cfg, models, scenes, images_per_scene, splits))


def check_resumable(out: Path, cfg: SynthConfig, models: str, scenes: int, images_per_scene: int,
                    splits: list[str]) -> None:
    """A resumed run must have the settings of the run it continues (else its scenes would mix with other ones)."""
    p = out / "synth_config.json"
    if not p.is_file():
        return  # nothing was written yet: a fresh run
    try:
        old = json.loads(p.read_text())
    except json.JSONDecodeError:
        raise FloseInputError(p, "unreadable settings of the interrupted run", "start over with --overwrite") from None
    new = json.loads(json.dumps(_synth_config(cfg, models, scenes, images_per_scene, splits)))
    if old != new:
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        raise FloseInputError(p, f"the interrupted run had other settings ({', '.join(diff)} differ)",
                              "resume with the same command, or start over with --overwrite")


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
    """A scene's ``scene_camera.json``, ``scene_gt.json`` and ``scene_gt_info.json`` (keys: image ids); the last one
    written marks the scene finished (:func:`finished_scene`)."""
    write_json(scene_dir / "scene_camera.json", cams)
    write_json(scene_dir / "scene_gt.json", gts)
    write_json(scene_dir / "scene_gt_info.json", infos)


def finished_scene(scene_dir: Path, images_per_scene: int) -> tuple[dict, dict] | None:
    """(gts, infos) of a scene a previous run finished (all three annotation files, every image id), else None."""
    files = [scene_dir / n for n in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")]
    if not all(f.is_file() for f in files):
        return None
    try:
        gts, infos = (json.loads(f.read_text()) for f in files[1:])
    except json.JSONDecodeError:
        return None
    if set(gts) != {str(i) for i in range(images_per_scene)} or set(infos) != set(gts):
        return None
    return gts, infos


def bop19_targets(scene_id: int, im_id: int, gts: list, infos: list, min_visib_fract: float) -> list[dict]:
    """``test_targets_bop19.json`` entries of one image: per object id, the instances at least
    ``min_visib_fract`` visible (objects with none are not listed)."""
    cnt: dict[int, int] = {}
    for g, inf in zip(gts, infos):
        if inf["visib_fract"] >= min_visib_fract:
            cnt[g["obj_id"]] = cnt.get(g["obj_id"], 0) + 1
    return [{"im_id": im_id, "inst_count": c, "obj_id": o, "scene_id": scene_id} for o, c in sorted(cnt.items())]
