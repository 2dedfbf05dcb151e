"""Synthetic BOP datasets: :func:`generate_dataset` writes cluttered table-top RGB-D scenes with exact ground truth.

The dataset is a complete BOP dataset (layout: :mod:`flose.synth.writer`) that :class:`flose.io.bop.BopDataset`
reads. The parts: :mod:`~flose.synth.config` (parameters), :mod:`~flose.synth.objects` (the built-in objects, built
from :mod:`~flose.synth.meshgen`), :mod:`~flose.synth.scene` (arrangements and cameras; textures from
:mod:`~flose.synth.textures`), :mod:`~flose.synth.lighting`, :mod:`~flose.synth.compose` (one view and its
annotations), :mod:`~flose.synth.sensor` (RGB and depth artefacts) and :mod:`~flose.synth.writer`.

Deterministic: same seed and config => the same bytes. Each scene and each image has its own
sub-seed ``(seed, crc32(split), scene_id, ...)``, so splits and scenes differ, and a split comes
out the same whichever other splits are generated with it.
"""

from __future__ import annotations

import dataclasses
import re
import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from flose.errors import FloseInputError
from flose.geometry.mesh import compute_model_info
from flose.geometry.render import Renderer
from flose.io.bop import model_info_to_json, parse_models_info
from flose.io.files import atomic_write_bytes, read_json, write_json
from flose.io.mesh import load_mesh, save_ply
from flose.synth.compose import ImageMaker
from flose.synth.config import SynthConfig
from flose.synth.objects import DEFAULT_IDS, builtin_objects, resolve_builtin_ids
from flose.synth.scene import Asset, make_scene
from flose.synth.writer import (Writer, bop19_targets, check_resumable, finished_scene, prepare_output, write_camera,
                                write_image, write_scene_annotations, write_synth_config)
from flose.types import ObjectModel, Symmetries

__all__ = ["SynthConfig", "generate_dataset"]

_PLY_NAME = re.compile(r"^obj_(\d+)\.ply$", re.IGNORECASE)


def _rng(seed: int, *keys: int) -> np.random.Generator:
    """The generator of one scene or image: seeded by ``(seed, *keys)``, independent of every other key."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFFFFFFFFFF, *[int(k) for k in keys]]))


def _split_key(split: str) -> int:
    """A split's seed key: its name's CRC-32, so a split does not depend on the others generated with it."""
    return zlib.crc32(split.encode("utf-8"))


def _builtin_models(out_models: Path, ids: tuple[int, ...]) -> dict[int, ObjectModel]:
    """Write the built-in objects ``ids`` and their models_info.json to ``out_models``; return the models as read
    back."""
    info = {}
    for model, sym in builtin_objects(ids):
        oid = int(model.obj_id)
        save_ply(model, out_models / f"obj_{oid:06d}.ply")
        info[str(oid)] = model_info_to_json(compute_model_info(model, sym))
    write_json(out_models / "models_info.json", info)
    # render what readers will load (float32 PLY vertices)
    return {int(k): load_mesh(out_models / f"obj_{int(k):06d}.ply", int(k)) for k in info}


def _user_models(src: Path, out_models: Path) -> dict[int, ObjectModel]:
    """Import a BOP models folder: check that the meshes are in mm, copy the folder (meshes and textures) to
    ``out_models`` unless it is that folder, and write a models_info.json with an entry for every mesh (computed
    where the source has none)."""
    src = Path(src)
    if not src.is_dir():
        raise FloseInputError(src, "models folder not found", "pass a BOP models/ folder with obj_XXXXXX.ply files")
    plys = {}
    for p in sorted(src.iterdir()):
        m = _PLY_NAME.match(p.name)
        if m and p.is_file():
            plys[int(m.group(1))] = p
    if not plys:
        raise FloseInputError(src, "no obj_XXXXXX.ply models in this folder", "BOP names models obj_000001.ply, obj_000002.ply, ...")
    info_path = src / "models_info.json"
    raw: dict[int, dict] = {}
    parsed = {}
    if info_path.is_file():
        data = read_json(info_path, "models_info.json")
        parsed = parse_models_info(data, info_path)
        raw = {int(k): v for k, v in data.items()}
    models, info_out = {}, {}
    for oid, p in plys.items():
        model = load_mesh(p, oid)
        size = float(np.linalg.norm(np.ptp(model.vertices, axis=0)))
        entry = raw.get(oid)
        if entry is None:
            entry = model_info_to_json(compute_model_info(model, Symmetries()))
        diameter = float(entry["diameter"]) if oid not in parsed else parsed[oid].diameter
        if diameter < 5.0 or size < 5.0:
            raise FloseInputError(p, f"model is {size:.4g} units across (diameter {diameter:.4g}): it looks like metres, "
                                     "BOP models are in millimetres",
                                  "scale the mesh (and the models_info.json values) by 1000")
        models[oid] = model
        info_out[str(oid)] = entry
    same = out_models.resolve() == src.resolve() if out_models.exists() else False
    if not same:
        for p in sorted(src.iterdir()):  # meshes and their textures
            if p.is_file() and not p.name.startswith(".") and p.name != "models_info.json":
                atomic_write_bytes(out_models / p.name, p.read_bytes())
    write_json(out_models / "models_info.json", info_out)
    return models


def generate_dataset(
    out_dir: str | Path,
    models_dir: str | Path | None = None,
    scenes: int = 2,
    images_per_scene: int = 5,
    seed: int | None = None,
    splits: tuple[str, ...] | list[str] = ("train_pbr", "test"),
    config: SynthConfig | None = None,
    progress: bool = True,
    overwrite: bool = False,
    resume: bool = False,
    builtin: Sequence[int] | str | None = None,
) -> dict:
    """Write a synthetic BOP dataset to ``out_dir`` and return timing statistics.

    models_dir: a BOP models folder (obj_XXXXXX.ply, optional models_info.json) whose objects are
        used (copied to ``out_dir/models``); None writes the built-in procedural objects.
    builtin: which built-in objects when ``models_dir`` is None (``flose.synth.objects.resolve_builtin_ids``):
        None = the default set 1-7, ``"all"`` adds the hard objects (:data:`~flose.synth.objects.HARD_IDS`).
    scenes: scenes per split; images_per_scene: views of each scene.
    seed: overrides ``config.seed`` when given. Same seed and config => identical files.
    splits: split folders to write; ``train*`` splits store JPEG RGB, the others PNG.
        ``test_targets_bop19.json`` lists the instances of split ``test`` with
        ``visib_fract >= config.min_visib_fract``.
    overwrite: a split folder that exists and is not empty is an error (old scenes would mix
        with the new ones); with overwrite=True it is deleted first.
    resume: continue an interrupted run into the same folder with the same settings (``synth_config.json`` must
        match): finished scenes are kept, the others are generated; the result is the same files as an
        uninterrupted run.

    Returns ``{"out_dir", "images", "seconds", "images_per_second", "setup_seconds",
    "splits": {split: {"scenes", "images", "instances", "seconds", "images_per_second"}}}``
    (``seconds`` wall clock; ``setup_seconds``: writing the models and building the renderer).
    Raises FloseInputError for a bad models folder (missing, no meshes, meshes in metres) or a
    bad config.
    """
    cfg = dataclasses.replace(config) if config is not None else SynthConfig()
    if seed is not None:
        cfg.seed = int(seed)
    cfg.validate()
    splits = _check_request(scenes, images_per_scene, splits)
    if models_dir is not None and builtin is not None:
        raise FloseInputError(Path(models_dir), "both a models folder and a built-in object selection given",
                              "pass one of them (--models or --builtin)")
    try:
        ids = resolve_builtin_ids(builtin)
    except ValueError as e:
        raise FloseInputError(None, str(e), "pass --builtin default, all or catalogue ids like 1,5,8",
                              field="--builtin") from None
    # "builtin" keeps the default set's record (and resumability) unchanged
    source = "builtin" if ids == DEFAULT_IDS else "builtin:" + ",".join(map(str, ids))
    scenes, images_per_scene = int(scenes), int(images_per_scene)
    out = Path(out_dir)
    if resume and overwrite:
        raise FloseInputError(out, "resume and overwrite both given", "pass one of them")
    if resume:
        check_resumable(out, cfg, source if models_dir is None else str(models_dir), scenes, images_per_scene, splits)
    prepare_output(out, splits, overwrite, resume)
    t_start = time.perf_counter()
    out_models = out / "models"
    models = _builtin_models(out_models, ids) if models_dir is None else _user_models(Path(models_dir), out_models)
    write_camera(out, cfg)
    write_synth_config(out, cfg, source if models_dir is None else str(models_dir), scenes, images_per_scene,
                       splits)
    renderer = Renderer(models)
    assets = [Asset.of(oid, oid, m) for oid, m in sorted(models.items())]
    maker = ImageMaker(cfg, renderer)
    setup_seconds = time.perf_counter() - t_start

    bar = None
    if progress:
        bar = tqdm(total=len(splits) * scenes * images_per_scene, unit="img", desc="synth", leave=False)
    stats = {"out_dir": str(out), "setup_seconds": setup_seconds, "splits": {}}
    targets: list[dict] = []
    writer = Writer()
    try:
        for split in splits:
            t0 = time.perf_counter()
            n_inst = 0
            for scene_id in range(scenes):
                done = finished_scene(out / split / f"{scene_id:06d}", images_per_scene) if resume else None
                if done is not None:  # kept from the interrupted run: only its targets are collected again
                    gts, infos = done
                    for im_id in range(images_per_scene):
                        n_inst += len(gts[str(im_id)])
                        if split == "test":
                            targets += bop19_targets(scene_id, im_id, gts[str(im_id)], infos[str(im_id)], cfg.min_visib_fract)
                    if bar is not None:
                        bar.update(images_per_scene)
                    continue
                n_inst += _write_scene(out, split, scene_id, images_per_scene, cfg, assets, renderer, maker, writer,
                                       targets, bar)
            dt = time.perf_counter() - t0
            n_im = scenes * images_per_scene
            stats["splits"][split] = {"scenes": scenes, "images": n_im, "instances": n_inst, "seconds": dt,
                                      "images_per_second": n_im / dt if dt > 0 else float("inf")}
    finally:
        writer.close()
        if bar is not None:
            bar.close()
    if "test" in splits:
        write_json(out / "test_targets_bop19.json", targets)
    total = sum(s["images"] for s in stats["splits"].values())
    secs = time.perf_counter() - t_start
    stats.update(images=total, seconds=secs, images_per_second=total / secs if secs > 0 else float("inf"))
    return stats


def _check_request(scenes, images_per_scene, splits) -> list[str]:
    """The split names as a list; FloseInputError for counts below 1 or bad split names."""
    if int(scenes) < 1 or int(images_per_scene) < 1:
        raise FloseInputError(None, f"scenes = {scenes}, images_per_scene = {images_per_scene}", "both must be >= 1",
                              field="generate_dataset")
    splits = list(splits)
    if not splits or len(set(splits)) != len(splits) or any(not s or "/" in s or s.startswith("models") for s in splits):
        raise FloseInputError(None, f"bad split names {splits}", "e.g. ('train_pbr', 'test')", field="splits")
    return splits


def _write_scene(out: Path, split: str, scene_id: int, images_per_scene: int, cfg: SynthConfig, assets: list[Asset],
                 renderer: Renderer, maker: ImageMaker, writer: Writer, targets: list[dict], bar) -> int:
    """Generate and write one scene of ``split`` (its images, then its annotations); append the test targets of
    split ``test`` to ``targets``; return the number of annotated instances."""
    sk = _split_key(split)
    jpg_quality = cfg.jpg_quality if split.startswith("train") else None
    scene = make_scene(_rng(cfg.seed, sk, scene_id, 0), cfg, assets, renderer)
    sd = out / split / f"{scene_id:06d}"
    cams, gts_all, infos_all = {}, {}, {}
    n_inst = 0
    for im_id in range(images_per_scene):
        rng = _rng(cfg.seed, sk, scene_id, 1, im_id)
        rgb, depth, cam_e, gts, infos, masks = maker.make(scene, rng)
        write_image(writer, sd, im_id, rgb, depth, masks, jpg_quality)
        cams[str(im_id)] = cam_e
        gts_all[str(im_id)] = gts
        infos_all[str(im_id)] = infos
        n_inst += len(gts)
        if split == "test":
            targets += bop19_targets(scene_id, im_id, gts, infos, cfg.min_visib_fract)
        if bar is not None:
            bar.set_description(f"synth {split}")
            bar.update(1)
    writer.wait()  # the scene's images are on disk before its annotations
    write_scene_annotations(sd, cams, gts_all, infos_all)
    return n_inst
