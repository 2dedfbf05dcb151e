"""Units are checked wherever depth enters: the lifted cloud's extent against the diameter (a failed pose with the
reason), poses behind the camera are failed, and `flose check` names the file with the wrong depth_scale, diameter
or mesh units."""

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from flose.errors import FloseInputError
from flose.inference.config import InferenceConfig
from flose.inference.estimator import PoseEstimator
from flose.inference.stages import lift_request
from flose.inference.types import PoseRequest
from flose.io.bop import BopDataset
from flose.io.check import check_dataset
from flose.synth import SynthConfig, generate_dataset
from tests.helpers.paths import shared_path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("units") / "ds"
    generate_dataset(root, scenes=1, images_per_scene=2, seed=0, splits=("test",), config=SynthConfig(width=160, height=120))
    return root


def _copy(data, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(data, d)
    return d


def _scale_depth(root, factor):
    for p in root.glob("test/*/scene_camera.json"):
        cam = json.loads(p.read_text())
        for k in cam:
            cam[k]["depth_scale"] = cam[k].get("depth_scale", 1.0) * factor
        p.write_text(json.dumps(cam))


def _request(root, factor=1.0, diameter_factor=1.0):
    ds = BopDataset(root)
    fr = ds.frame("test", 0, 0, masks="mask_visib")
    g = max(fr.gts, key=lambda g: fr.masks_visib[g.gt_id].sum())
    return PoseRequest(depth=fr.depth * factor, camera=fr.camera, model=ds.model(g.obj_id),
                       diameter=ds.models_info[g.obj_id].diameter * diameter_factor, mask=fr.masks_visib[g.gt_id],
                       key=(0, 0, g.obj_id, g.gt_id))


def test_lift_accepts_right_units(data):
    assert len(lift_request(_request(data)).points) > 16


@pytest.mark.parametrize("factor,diam", [(10.0, 1.0), (0.1, 1.0), (1.0, 10.0), (1.0, 0.1)])
def test_lift_refuses_depth_or_diameter_10x_off(data, factor, diam):
    with pytest.raises(FloseInputError) as ei:
        lift_request(_request(data, factor, diam))
    assert "depth_scale or diameter units?" in str(ei.value) and "\n" not in str(ei.value)


def test_pose_behind_the_camera_is_failed():
    sol = SimpleNamespace(ok=True, message="", inlier_ratio=1.0, fitness=1.0,
                          model_to_camera=lambda: (np.eye(3), np.array([0.0, 0.0, -500.0])))
    pick = SimpleNamespace(pose=sol, depth_check=lambda v: 0.9, appearance_check=lambda v: 0.9,
                           T_mm=np.zeros((0, 3)), T_hat_mm=np.zeros((0, 3)))
    view = SimpleNamespace(request=SimpleNamespace(model=SimpleNamespace(obj_id=1), score=1.0, key="k"))
    stub = SimpleNamespace(config=InferenceConfig.preset("paper"))
    e = PoseEstimator._estimate_of(stub, view, pick)
    assert e.status == "failed" and "behind the camera" in e.message and e.score == 0.0 and not e.ok
    sol.model_to_camera = lambda: (np.eye(3), np.array([0.0, 0.0, 500.0]))
    assert PoseEstimator._estimate_of(stub, view, pick).status == "ok"


def test_check_passes_the_clean_set(data):
    rep = check_dataset(data)
    assert rep.ok, rep.problems


@pytest.mark.parametrize("factor", [10.0, 0.1])
def test_check_catches_depth_scale_10x_off(data, tmp_path, factor):
    d = _copy(data, tmp_path)
    orig = json.loads((d / "test" / "000000" / "scene_camera.json").read_text())["0"]["depth_scale"]
    _scale_depth(d, factor)
    rep = check_dataset(d)
    hits = [p for p in rep.problems if "looks wrong" in p and "scene_camera.json" in p]
    assert hits, rep.problems
    assert f"try depth_scale {orig:g})" in hits[0]


def test_check_names_the_root_camera_json_when_it_gives_depth_scale(data, tmp_path):
    d = _copy(data, tmp_path)
    for p in d.glob("test/*/scene_camera.json"):
        cam = json.loads(p.read_text())
        for k in cam:
            cam[k].pop("depth_scale", None)
        p.write_text(json.dumps(cam))
    root = json.loads((d / "camera.json").read_text())
    root["depth_scale"] = root.get("depth_scale", 1.0) * 10
    (d / "camera.json").write_text(json.dumps(root))
    rep = check_dataset(d)
    assert any(p.startswith(str(d / "camera.json")) and "depth_scale" in p for p in rep.problems), rep.problems


def test_check_catches_diameters_and_meshes_in_metres(data, tmp_path):
    d = _copy(data, tmp_path)
    p = d / "models" / "models_info.json"
    info = json.loads(p.read_text())
    for k in info:
        info[k]["diameter"] = info[k]["diameter"] / 1000.0
    p.write_text(json.dumps(info))
    rep = check_dataset(d)
    assert any("models_info.json" in x and "metres" in x for x in rep.problems), rep.problems
    assert any(".ply" in x and "disagrees with models_info diameter" in x for x in rep.problems), rep.problems


def test_check_catches_a_mesh_in_metres(data, tmp_path):
    import trimesh

    d = _copy(data, tmp_path)
    ply = sorted((d / "models").glob("obj_*.ply"))[0]
    m = trimesh.load(str(ply), process=False, force="mesh")
    m.vertices = m.vertices / 1000.0
    m.export(str(ply))
    rep = check_dataset(d)
    assert any(str(ply) in x and "metres" in x for x in rep.problems), rep.problems


@pytest.mark.parametrize("factor", [0.1, 10.0])
def test_real_lmo_with_wrong_depth_scale_is_flagged_by_check(tmp_path, factor):
    src = shared_path("data", "real", "lmo")
    d = tmp_path / "lmo"
    shutil.copytree(src, d)
    _scale_depth(d, factor)
    rep = check_dataset(d)
    assert any("scene_camera.json" in p and "depth_scale" in p for p in rep.problems), rep.problems
