"""A user's example folder through :class:`~flose.inference.estimator.PoseEstimator` (``flose predict --input
DIR``), the megapose habit::

    DIR/rgb.png (or rgb.jpg)  depth.png  camera.json {"cam_K": [...9], "depth_scale": 1.0}  model.ply (mm)
        mask.png  (or  inputs.json {"box": [x, y, w, h]})   optional object.json {"obj_id": 1, "diameter": mm}

-> ``OUT/pose.json`` (status, R row-major, t mm, score, per-stage seconds, the inference settings),
``OUT/overlay.png`` (labelled), ``OUT/scene.ply`` (the observed points plus the posed model's vertices in red,
camera frame, mm). :func:`write_example` lays out one annotated BOP instance as such a folder.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError
from flose.geometry.camera import depth_to_points
from flose.geometry.mesh import compute_model_info
from flose.geometry.render import Renderer
from flose.inference.estimator import PoseEstimator
from flose.inference.types import MIN_MEDIAN_DEPTH_MM, PoseEstimate, PoseRequest
from flose.io.bop import BopDataset, parse_camera
from flose.io.files import check_writable, read_depth, read_json, read_mask, read_rgb, write_json, write_png
from flose.io.mesh import load_mesh, write_points_ply
from flose.types import Symmetries
from flose.viz import grey_background, overlay_poses


#: Example folders that ship with the package (``load_example("lmo_can")``).
EXAMPLES_DIR = Path(__file__).resolve().parents[1] / "assets" / "examples"


def _diameter(obj: dict, model, model_p: Path, obj_p: Path) -> float:
    """The object's diameter (mm) from object.json, checked against the mesh, or the mesh's own."""
    mesh_d = compute_model_info(model, Symmetries()).diameter
    if mesh_d < 5.0:
        raise FloseInputError(model_p, f"mesh is {mesh_d:.3g} units across: it looks like metres", "scale the mesh to millimetres (x 1000)")
    if obj.get("diameter") is None:
        return mesh_d
    try:
        d = float(obj["diameter"])
    except (TypeError, ValueError):
        raise FloseInputError(obj_p, f"diameter {obj['diameter']!r} is not a number", "give the diameter in mm, or leave it out") from None
    if not np.isfinite(d) or d <= 0:
        raise FloseInputError(obj_p, f"diameter {obj['diameter']!r} is not a positive length", "give the diameter in mm, or leave it out")
    if d < 5.0:
        raise FloseInputError(obj_p, f"diameter {d:.3g}: it looks like metres", "give the diameter in mm (x 1000)")
    if not 0.5 < d / mesh_d < 2.0:
        raise FloseInputError(obj_p, f"diameter {d:.1f} mm disagrees with the mesh ({mesh_d:.1f} mm across)",
                              "fix the diameter, or leave it out to use the mesh's")
    return d


def _read_box(path: Path) -> tuple[float, float, float, float]:
    """inputs.json's ``box``: 4 finite numbers [x, y, w, h] px with w, h > 0."""
    data = read_json(path, "inputs.json")
    box = data.get("box") if isinstance(data, dict) else None
    fix = 'write {"box": [x, y, w, h]} in pixels'
    if not isinstance(box, (list, tuple)) or len(box) != 4:
        raise FloseInputError(path, "box missing or not [x, y, w, h]", fix)
    try:
        vals = tuple(float(v) for v in box)
    except (TypeError, ValueError):
        raise FloseInputError(path, f"box {box!r} is not 4 numbers", fix) from None
    if not all(np.isfinite(vals)) or vals[2] <= 0 or vals[3] <= 0:
        raise FloseInputError(path, f"box {list(vals)} needs finite values and a positive width and height", fix)
    return vals


def load_example(in_dir: str | Path) -> PoseRequest:
    """Read a user's example folder (see the module docstring), or a bundled one by name (``"lmo_can"``: a real
    LM-O image), into a :class:`PoseRequest` (key: the folder). The model's obj_id is object.json's, else 0
    (unknown)."""
    d = Path(in_dir)
    if not d.is_dir() and (EXAMPLES_DIR / str(in_dir)).is_dir():
        d = EXAMPLES_DIR / str(in_dir)  # a bundled example by name, e.g. "lmo_can"
    if not d.is_dir():
        raise FloseInputError(d, "input folder not found", "pass a folder with rgb.png, depth.png, camera.json, model.ply, mask.png")
    cam_p = d / "camera.json"
    if not cam_p.is_file():
        raise FloseInputError(cam_p, "camera.json missing", 'write {"cam_K": [fx,0,cx,0,fy,cy,0,0,1], "depth_scale": 1.0}')
    rgb_p = next((d / n for n in ("rgb.png", "rgb.jpg", "rgb.jpeg") if (d / n).is_file()), None)
    rgb = read_rgb(rgb_p) if rgb_p is not None else None
    cam = parse_camera(read_json(cam_p, "camera.json"), cam_p)
    depth = read_depth(d / "depth.png", cam.depth_scale)
    H, W = depth.shape
    cam = type(cam)(K=cam.K, width=W, height=H, depth_scale=cam.depth_scale)
    if rgb is not None and rgb.shape[:2] != depth.shape:
        raise FloseInputError(rgb_p, f"rgb {rgb.shape[:2]} and depth {depth.shape} differ in size", "register the depth to the RGB image")
    valid = depth[depth > 0]
    if valid.size and float(np.median(valid)) < MIN_MEDIAN_DEPTH_MM:
        raise FloseInputError(d / "depth.png", f"median depth is {float(np.median(valid)):.3g} mm: the units look like metres",
                              "set depth_scale in camera.json so that png * depth_scale is in mm")
    model_p = next((d / n for n in ("model.ply", "model.obj", "mesh.ply", "mesh.obj") if (d / n).is_file()), None)
    if model_p is None:
        raise FloseInputError(d / "model.ply", "object mesh missing", "copy the object's mesh (mm) as model.ply")
    obj_p = d / "object.json"
    obj = read_json(obj_p, "object.json") if obj_p.is_file() else {}
    if not isinstance(obj, dict):
        raise FloseInputError(obj_p, "object.json is not a JSON object", 'write {"obj_id": 1, "diameter": 120.5}')
    try:
        obj_id = int(obj.get("obj_id", 0))
    except (TypeError, ValueError):
        raise FloseInputError(obj_p, f"obj_id {obj.get('obj_id')!r} is not an integer", "give the BOP object id, or leave it out") from None
    model = load_mesh(model_p, obj_id)
    diameter = _diameter(obj, model, model_p, obj_p)
    mask = box = None
    if (d / "mask.png").is_file():
        mask = read_mask(d / "mask.png", depth.shape)
        if not mask.any():
            raise FloseInputError(d / "mask.png", "mask is empty", "the object's pixels must be non-zero")
    elif (d / "inputs.json").is_file():
        box = _read_box(d / "inputs.json")
    else:
        raise FloseInputError(d / "mask.png", "no mask.png and no inputs.json with a box", "add the object's mask or a box")
    try:
        return PoseRequest(depth=depth, camera=cam, model=model, diameter=diameter, rgb=rgb, mask=mask, box=box, key=str(d))
    except FloseInputError as e:
        raise FloseInputError(d, e.problem, e.fix, field=e.field) from None


def predict_example(est: PoseEstimator, in_dir: str | Path, out_dir: str | Path,
                    request: PoseRequest | None = None) -> PoseEstimate:
    """Estimate the pose in an example folder; write pose.json (with the inference settings), overlay.png (labelled)
    and scene.ply to ``out_dir``. pose.json's obj_id: object.json's, else the id the checkpoint was trained on this
    mesh under, else null."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FloseInputError(out, "output folder is a file", "pass a folder for pose.json, overlay.png and scene.ply")
    check_writable(out / "pose.json", "output folder")
    req = request if request is not None else load_example(in_dir)
    e = est.estimate([req])[0]
    oid = int(req.model.obj_id) or est.object_id(req.model)
    write_json(out / "pose.json", {**e.to_json(), "obj_id": oid, "input": str(Path(in_dir).resolve()),
                                   "checkpoint": str(est.run_dir), "inference_config": est.config.to_dict()})
    if e.ok:
        label = f"obj {oid if oid is not None else '?'} score {e.score:.2f}" + (" LOW" if e.status == "low_confidence" else "")
        img = overlay_poses(req.rgb, req.depth, req.camera.K, [(int(req.model.obj_id), e.R, e.t, None, label)],
                            Renderer({int(req.model.obj_id): req.model}))
    else:
        img = grey_background(req.rgb, req.depth, req.depth.shape)
    write_png(out / "overlay.png", img)
    pts, pix = depth_to_points(req.depth, req.camera.K, req.depth > 0)
    step = max(1, len(pts) // 200_000)
    pts, pix = pts[::step], pix[::step]
    col = req.rgb[pix[:, 1], pix[:, 0]] if req.rgb is not None else np.full((len(pts), 3), 160, np.uint8)
    mv = req.model.vertices @ e.R.T + e.t
    write_points_ply(out / "scene.ply", np.concatenate([pts, mv]),
                     np.concatenate([col, np.tile(np.array([[255, 0, 0]], np.uint8), (len(mv), 1))]))
    return e


def write_example(dataset: str | Path, split: str, scene_id: int, im_id: int, out_dir: str | Path,
                  gt_id: int | None = None) -> Path:
    """Lay out one annotated BOP instance as an example folder (rgb.png, depth.png, camera.json, mask.png from
    mask_visib, model.ply, object.json with the GT pose for reference). ``gt_id`` None: the most visible one."""
    ds = BopDataset(dataset)
    fr = ds.frame(split, scene_id, im_id, masks="mask_visib")
    if not fr.gts:
        raise FloseInputError(ds.scene_dir(split, scene_id), f"image {im_id} has no GT instances", "pick an annotated image")
    g = max(fr.gts, key=lambda g: fr.masks_visib[g.gt_id].sum()) if gt_id is None else next(x for x in fr.gts if x.gt_id == gt_id)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sd = ds.scene_dir(split, scene_id)
    rgb_p = ds.find_image(sd, "rgb", im_id)
    if rgb_p is not None and rgb_p.suffix == ".png":
        shutil.copyfile(rgb_p, out / "rgb.png")
    elif fr.rgb is not None:
        write_png(out / "rgb.png", fr.rgb)
    shutil.copyfile(ds.find_image(sd, "depth", im_id), out / "depth.png")
    write_json(out / "camera.json", {"cam_K": fr.camera.K.reshape(9).tolist(), "depth_scale": fr.camera.depth_scale})
    write_png(out / "mask.png", fr.masks_visib[g.gt_id].astype(np.uint8) * 255)
    shutil.copyfile(ds.models_dir / f"obj_{g.obj_id:06d}.ply", out / "model.ply")
    write_json(out / "object.json", {"obj_id": g.obj_id, "diameter": ds.models_info[g.obj_id].diameter,
                                     "gt_for_reference": {"R": g.R.reshape(9).tolist(), "t": g.t.tolist(),
                                                          "source": f"{Path(dataset).name}/{split}/{scene_id}/{im_id}/{g.gt_id}"}})
    return out
