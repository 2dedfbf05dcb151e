"""BOP datasets (scene-wise layout of bop_toolkit ``docs/bop_datasets_format.md``): read and write.

Layout::

    ROOT/models/obj_XXXXXX.ply + models_info.json     (also models_eval/, models_cad/ ...)
    ROOT/camera.json                                  (optional, dataset-wide camera)
    ROOT/test_targets_bop19.json
    ROOT/SPLIT/SCENE/scene_camera.json   {im_id: {cam_K (9, row-major), depth_scale, ...}}
                     scene_gt.json       {im_id: [{obj_id, cam_R_m2c (9), cam_t_m2c (3, mm)}, ...]}
                     scene_gt_info.json  {im_id: [{bbox_obj, bbox_visib, px_count_*, visib_fract}, ...]}
                     rgb/IMID.png|jpg  depth/IMID.png (uint16, mm = png * depth_scale)
                     mask/IMID_GTID.png  mask_visib/IMID_GTID.png

All readers raise :class:`FloseInputError` with the file and field at fault.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError
from flose.geometry.symmetry import parse_symmetries
from flose.io.fields import BAD_VALUE, id_key, json_object, number, vec
from flose.io.files import read_depth, read_json, read_mask, read_rgb
from flose.io.mesh import load_mesh
from flose.types import Camera, Frame, GTInstance, ModelInfo, ObjectModel, Target

def parse_camera(entry: dict, path, where: str = "", width: int | None = None, height: int | None = None) -> Camera:
    """A ``scene_camera.json`` entry (or root ``camera.json``) -> Camera. K must be 3x3."""
    if not isinstance(entry, dict):
        raise FloseInputError(path, f"{where}camera entry is not an object", "see BOP scene_camera.json format")
    if "cam_K" in entry:
        K = vec(path, "cam_K", entry["cam_K"], 9, where).reshape(3, 3)
    elif all(k in entry for k in ("fx", "fy", "cx", "cy")):
        fx, fy, cx, cy = (number(path, k, entry[k], where) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    else:
        raise FloseInputError(path, f"{where}cam_K missing", "add cam_K: 9 numbers, row-major 3x3 intrinsics")
    if "depth_scale" not in entry:
        raise FloseInputError(path, f"{where}depth_scale missing",
                              "add depth_scale: depth_mm = png * depth_scale (1.0 if the PNG stores mm, 0.1 for 0.1 mm units)")
    ds = number(path, "depth_scale", entry["depth_scale"], where)
    if not (ds > 0 and math.isfinite(ds)):
        raise FloseInputError(path, f"{where}depth_scale = {ds} is not positive", "depth_mm = png * depth_scale")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-6 or abs(K[2, 0]) + abs(K[2, 1]) + abs(K[1, 0]) > 1e-6:
        raise FloseInputError(path, f"{where}cam_K {K.ravel().tolist()} is not an upper-triangular pinhole K with K[2,2]=1",
                              "cam_K is [fx, 0, cx, 0, fy, cy, 0, 0, 1]")
    w = entry.get("width", width) or round(2 * K[0, 2])
    h = entry.get("height", height) or round(2 * K[1, 2])
    w, h = number(path, "width", w, where, integer=True), number(path, "height", h, where, integer=True)
    if not (0 < w <= 100_000 and 0 < h <= 100_000):
        raise FloseInputError(path, f"{where}image size {w} x {h} is not positive (or cx, cy are off the image)",
                              "give width and height in pixels; cam_K's cx, cy inside the image")
    return Camera(K=K, width=w, height=h, depth_scale=ds)


def read_camera(path: str | Path) -> Camera:
    """A camera JSON file (a ``camera.json`` with ``cam_K`` and ``depth_scale``, as in an example folder or a BOP
    dataset root) -> Camera (K in px, depth_scale: depth_mm = png * depth_scale)."""
    return parse_camera(read_json(path, "camera file"), path)


def parse_models_info(data: dict, path) -> dict[int, ModelInfo]:
    if not isinstance(data, dict):
        raise FloseInputError(path, "models_info.json is not an object {obj_id: {...}}", "see BOP models_info.json")
    out = {}
    for k, e in data.items():
        oid = id_key(path, k, "object id")
        if not isinstance(e, dict) or "diameter" not in e:
            raise FloseInputError(path, f"obj {oid}: diameter missing", "run `flose check` or compute it as the max vertex distance (mm)")
        try:
            d = float(e["diameter"])
        except (TypeError, ValueError):
            raise FloseInputError(path, f"obj {oid}: diameter {e['diameter']!r} is not a number", "diameter in mm") from None
        if not (d > 0 and math.isfinite(d)):
            raise FloseInputError(path, f"obj {oid}: diameter {d} is not positive", "diameter in mm")
        mn = np.array([number(path, f"min_{a}", e.get(f"min_{a}", 0.0), f"obj {oid}: ") for a in "xyz"])
        sz = np.array([number(path, f"size_{a}", e.get(f"size_{a}", 0.0), f"obj {oid}: ") for a in "xyz"])
        out[oid] = ModelInfo(obj_id=oid, diameter=d, min_xyz=mn, size_xyz=sz, symmetries=parse_symmetries(e, path))
    return out


# --------------------------------------------------------------------------------------------- dataset
@dataclass(frozen=True)
class ImageKey:
    scene_id: int
    im_id: int


class BopDataset:
    """Reader of one BOP dataset folder. Cheap to create; files are read (and cached) on demand.

    root: dataset folder.  models_dir: name of the models folder (default: ``models``, else
    ``models_eval``). Metric evaluation uses ``models_eval`` when present, as BOP does.
    """

    def __init__(self, root: str | Path, models_dir: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FloseInputError(self.root, "dataset folder not found", "pass the folder that holds models/ and the split folders")
        if models_dir is None:
            for cand in ("models", "models_eval"):
                if (self.root / cand / "models_info.json").is_file():
                    models_dir = cand
                    break
            else:
                models_dir = "models"
        self.models_dir = self.root / models_dir
        self._models: dict[int, ObjectModel] = {}

    # ---- models
    @property
    def models_info(self) -> dict[int, ModelInfo]:
        return self._models_info(str(self.models_dir))

    @lru_cache(maxsize=4)
    def _models_info(self, models_dir: str) -> dict[int, ModelInfo]:
        p = Path(models_dir) / "models_info.json"
        return parse_models_info(read_json(p, "models_info.json"), p)

    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def model_path(self, obj_id: int) -> Path:
        return self.models_dir / f"obj_{int(obj_id):06d}.ply"

    def model(self, obj_id: int) -> ObjectModel:
        oid = int(obj_id)
        if oid not in self._models:
            if oid not in self.models_info:
                raise FloseInputError(self.models_dir / "models_info.json", f"obj_id {oid} not listed",
                                      f"known objects: {self.obj_ids()}")
            self._models[oid] = load_mesh(self.model_path(oid), oid)
        return self._models[oid]

    # ---- splits and scenes
    def split_dir(self, split: str) -> Path:
        d = self.root / split
        if not d.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("models"))
            raise FloseInputError(d, f"split {split!r} not found", f"splits here: {have}")
        return d

    def scene_ids(self, split: str) -> list[int]:
        d = self.split_dir(split)
        return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, split: str, scene_id: int) -> Path:
        return self.split_dir(split) / f"{int(scene_id):06d}"

    @lru_cache(maxsize=64)
    def scene_cameras(self, split: str, scene_id: int) -> dict[int, Camera]:
        p = self.scene_dir(split, scene_id) / "scene_camera.json"
        data = json_object(p, read_json(p, "scene_camera.json"), "scene_camera.json", "BOP: {im_id: {cam_K, depth_scale}}")
        root_cam = None
        if (self.root / "camera.json").is_file():
            root_cam = json_object(self.root / "camera.json", read_json(self.root / "camera.json", "camera.json"),
                               "camera.json", "BOP: {cx, cy, fx, fy, width, height, depth_scale}")
        out = {}
        for k, e in data.items():
            id_key(p, k)
            wh = {}
            if root_cam is not None:
                wh = {"width": root_cam.get("width"), "height": root_cam.get("height")}
            if not isinstance(e, dict):
                raise FloseInputError(p, f"image {str(k)[:20]}: camera entry is not an object", "BOP: {cam_K, depth_scale}")
            e2 = dict(e)
            if "depth_scale" not in e2 and root_cam is not None and "depth_scale" in root_cam:
                e2["depth_scale"] = root_cam["depth_scale"]
            out[int(k)] = parse_camera(e2, p, f"image {k}: ", **wh)
        return out

    @lru_cache(maxsize=64)
    def scene_gt(self, split: str, scene_id: int) -> dict[int, list[GTInstance]]:
        sd = self.scene_dir(split, scene_id)
        p = sd / "scene_gt.json"
        data = json_object(p, read_json(p, "scene_gt.json"), "scene_gt.json", "BOP: {im_id: [{obj_id, cam_R_m2c, cam_t_m2c}]}")
        info = {}
        pi = sd / "scene_gt_info.json"
        if pi.is_file():
            info = json_object(pi, read_json(pi, "scene_gt_info.json"), "scene_gt_info.json",
                           "BOP: {im_id: [{bbox_obj, bbox_visib, px_count_visib, visib_fract}]}")
        out = {}
        for k, lst in data.items():
            im = id_key(p, k)
            if not isinstance(lst, list):
                raise FloseInputError(p, f"image {k}: not a list of GT instances", "BOP: {im_id: [{obj_id, cam_R_m2c, cam_t_m2c}]}")
            infos = info.get(k, info.get(str(im), []))
            if not isinstance(infos, list):
                raise FloseInputError(pi, f"image {k}: not a list of GT infos", "one entry per scene_gt.json instance")
            gts = []
            for gi, e in enumerate(lst):
                where = f"image {k} gt {gi}: "
                if not isinstance(e, dict) or "obj_id" not in e:
                    raise FloseInputError(p, f"{where}obj_id missing", "each entry needs obj_id, cam_R_m2c, cam_t_m2c")
                R = vec(p, "cam_R_m2c", e.get("cam_R_m2c"), 9, where).reshape(3, 3)
                t = vec(p, "cam_t_m2c", e.get("cam_t_m2c"), 3, where)
                oid = number(p, "obj_id", e["obj_id"], where, integer=True)
                gts.append(GTInstance(obj_id=oid, gt_id=gi, R=R, t=t, **_gt_info(pi, infos[gi] if gi < len(infos) else {},
                                                                             f"image {k} gt {gi}: ")))
            out[im] = gts
        return out

    def image_ids(self, split: str, scene_id: int) -> list[int]:
        return sorted(self.scene_cameras(split, scene_id))

    def find_image(self, sd: Path, sub: str, im_id: int) -> Path | None:
        """Path of ``sd/sub/IMID.{png,jpg,jpeg,tif}`` or None."""
        for ext in (".png", ".jpg", ".jpeg", ".tif"):
            p = sd / sub / f"{im_id:06d}{ext}"
            if p.is_file():
                return p
        return None

    def frame(self, split: str, scene_id: int, im_id: int, rgb: bool = True, depth: bool = True,
              masks: str | None = None) -> Frame:
        """Load one image. ``masks``: None, ``"mask"``, ``"mask_visib"`` or ``"both"``."""
        sd = self.scene_dir(split, scene_id)
        cams = self.scene_cameras(split, scene_id)
        if im_id not in cams:
            raise FloseInputError(sd / "scene_camera.json", f"image {im_id} not listed", "check the image id")
        cam = cams[im_id]
        gts = self.scene_gt(split, scene_id).get(im_id, []) if (sd / "scene_gt.json").is_file() else []
        fr = Frame(scene_id=scene_id, im_id=im_id, camera=cam, gts=list(gts))
        if rgb:
            p = self.find_image(sd, "rgb", im_id) or self.find_image(sd, "gray", im_id)
            if p is not None:
                fr.rgb = read_rgb(p)
        if depth:
            p = self.find_image(sd, "depth", im_id)
            if p is None:
                raise FloseInputError(sd / "depth" / f"{im_id:06d}.png", "depth image not found", "RGB-D pose estimation needs depth/")
            fr.depth = read_depth(p, cam.depth_scale)
            if fr.depth.shape != (cam.height, cam.width):
                cam = Camera(K=cam.K, width=fr.depth.shape[1], height=fr.depth.shape[0], depth_scale=cam.depth_scale)
                fr.camera = cam
        shape = (fr.camera.height, fr.camera.width)
        for kind in (("mask", "mask_visib") if masks == "both" else (masks,) if masks else ()):
            store = fr.masks if kind == "mask" else fr.masks_visib
            for g in gts:
                p = sd / kind / f"{im_id:06d}_{g.gt_id:06d}.png"
                store[g.gt_id] = read_mask(p, shape)
        return fr

    def targets(self, split: str | None = None, filename: str = "test_targets_bop19.json",
                required: bool = False) -> list[Target]:
        """The targets of ``filename`` in the dataset root; when the file is absent (and not ``required``), every GT
        instance of every image of ``split``."""
        p = self.root / filename
        if not p.is_file() and required:
            raise FloseInputError(p, "targets file not found", f"check the name; the dataset root has "
                                  f"{sorted(x.name for x in self.root.glob('*targets*.json')) or 'no targets files'}")
        if not p.is_file() and split is not None:
            # no targets file: every GT instance of every image of the split is a target
            out = []
            for sc in self.scene_ids(split):
                for im, gts in self.scene_gt(split, sc).items():
                    cnt = defaultdict(int)
                    for g in gts:
                        cnt[g.obj_id] += 1
                    out += [Target(sc, im, o, n) for o, n in sorted(cnt.items())]
            return out
        return parse_targets(read_json(p, "targets file"), p)


def _gt_info(path, e, where) -> dict:
    """The GTInstance fields of one scene_gt_info.json entry (all optional), checked."""
    if not isinstance(e, dict):
        raise FloseInputError(path, f"{where}info entry is not an object", "BOP: {bbox_obj, bbox_visib, px_count_visib, visib_fract}")
    out = {"visib_fract": None, "px_count_visib": None, "bbox_obj": None, "bbox_visib": None}
    if e.get("visib_fract") is not None:
        out["visib_fract"] = number(path, "visib_fract", e["visib_fract"], where)
    if e.get("px_count_visib") is not None:
        out["px_count_visib"] = number(path, "px_count_visib", e["px_count_visib"], where, integer=True)
    for key in ("bbox_obj", "bbox_visib"):
        if e.get(key) is not None:
            out[key] = tuple(int(v) for v in vec(path, key, e[key], 4, where))
    return out


def parse_targets(data, path) -> list[Target]:
    if not isinstance(data, list):
        raise FloseInputError(path, "targets file is not a JSON list", "BOP: [{im_id, obj_id, scene_id, inst_count}, ...]")
    out = []
    for i, e in enumerate(data):
        try:
            out.append(Target(*(number(path, k, e[k] if k != "inst_count" else e.get(k, 1), f"entry {i}: ", integer=True)
                                for k in ("scene_id", "im_id", "obj_id", "inst_count"))))
        except FloseInputError:
            raise
        except BAD_VALUE:
            raise FloseInputError(path, f"entry {i} lacks scene_id/im_id/obj_id", "BOP: {im_id, obj_id, scene_id, inst_count}") from None
    return out


# --------------------------------------------------------------------------------------------- writers
def gt_to_json(obj_id: int, R: np.ndarray, t: np.ndarray) -> dict:
    return {"cam_R_m2c": [float(v) for v in np.asarray(R).reshape(9)],
            "cam_t_m2c": [float(v) for v in np.asarray(t).reshape(3)], "obj_id": int(obj_id)}


def camera_to_json(cam: Camera) -> dict:
    return {"cam_K": [float(v) for v in cam.K.reshape(9)], "depth_scale": float(cam.depth_scale)}


def model_info_to_json(info: ModelInfo) -> dict:
    """The ``models_info.json`` entry of one object (plain Python floats).

    Keys: diameter, min_x, min_y, min_z, size_x, size_y, size_z; symmetries_discrete (list of
    row-major 16-float lists, translation mm) and symmetries_continuous (list of
    ``{"axis": [x, y, z], "offset": [x, y, z] mm}``) only when present.
    """
    out = {"diameter": float(info.diameter)}
    for k, a in enumerate("xyz"):
        out[f"min_{a}"] = float(info.min_xyz[k])
    for k, a in enumerate("xyz"):
        out[f"size_{a}"] = float(info.size_xyz[k])
    sym = info.symmetries
    if sym is not None and len(sym.discrete) > 0:
        out["symmetries_discrete"] = [[float(v) + 0.0 for v in np.asarray(T, dtype=np.float64).reshape(16)]
                                      for T in sym.discrete]
    if sym is not None and len(sym.continuous) > 0:
        out["symmetries_continuous"] = [
            {"axis": [float(v) + 0.0 for v in np.asarray(a, dtype=np.float64).reshape(3)],
             "offset": [float(v) + 0.0 for v in np.asarray(o, dtype=np.float64).reshape(3)]}
            for a, o in sym.continuous]
    return out
