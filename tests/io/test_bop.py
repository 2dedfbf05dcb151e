import json

import numpy as np
import pytest
from PIL import Image

from tests.helpers.paths import shared_path
from flose.io.bop import BopDataset, parse_camera
from flose.io.results import read_detections, read_results_csv, write_results_csv
from flose.io.files import read_depth
from flose.types import Estimate
from flose.errors import FloseInputError
from flose.geometry.rigid import random_rotation


def test_reads_real_lmo():
    root = shared_path("data", "real", "lmo")
    ds = BopDataset(root)
    assert ds.obj_ids() == [5]
    assert abs(ds.models_info[5].diameter - 201.403586) < 1e-9
    assert ds.scene_ids("test") == [2]
    fr = ds.frame("test", 2, 3, masks="both")
    assert fr.rgb.shape == (480, 640, 3) and fr.rgb.dtype == np.uint8
    assert fr.depth.dtype == np.float32 and fr.depth.shape == (480, 640)
    assert fr.camera.depth_scale == 1.0 and abs(fr.camera.K[0, 0] - 572.4114) < 1e-6
    (g,) = fr.gts
    assert g.obj_id == 5 and abs(g.t[2] - 964.8) < 0.1 and g.px_count_visib == 4179
    assert fr.masks[0].sum() == 4329 and fr.masks_visib[0].sum() == 4179
    # depth is in mm: the visible front of the can lies a little in front of its centre (t_z = 964.8)
    med = np.median(fr.depth[fr.masks_visib[0] & (fr.depth > 0)])
    assert g.t[2] - 60 < med < g.t[2]
    (tg,) = ds.targets("test")
    assert (tg.scene_id, tg.im_id, tg.obj_id, tg.inst_count) == (2, 3, 5, 1)
    m = ds.model(5)
    assert m.vertices.shape == (22831, 3) and m.faces.shape == (45666, 3) and m.vertex_colors is not None


def _ests(n=5, seed=0):
    rng = np.random.default_rng(seed)
    return [Estimate(1, i // 2, 1 + i % 3, float(rng.random()), random_rotation(rng), rng.normal(size=3) * 100, 0.25 + i // 2)
            for i in range(n)]


def test_results_csv_round_trip(tmp_path):
    ests = _ests(7)
    p = tmp_path / "m_lmo-test.csv"
    write_results_csv(p, ests)
    assert p.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    back = read_results_csv(p)
    assert len(back) == 7
    for a, b in zip(ests, back):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert np.allclose(a.R, b.R, atol=1e-9) and np.allclose(a.t, b.t, atol=1e-6) and abs(a.score - b.score) < 1e-9
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temp file


def test_results_csv_validation(tmp_path):
    good = "scene_id,im_id,obj_id,score,R,t,time\n"
    R = "1 0 0 0 1 0 0 0 1"
    cases = {
        "bad header": ("scene,im,obj\n1,1,1,1," + R + ",0 0 1,1\n", "header"),
        "R8": (good + "1,1,1,0.5,1 0 0 0 1 0 0 0,0 0 100,1\n", "R has 8 values"),
        "t2": (good + f"1,1,1,0.5,{R},0 100,1\n", "t has 2 values"),
        "cols": (good + f"1,1,1,0.5,{R},0 0 100\n", "6 columns"),
        "time": (good + f"1,1,1,0.5,{R},0 0 100,1\n1,1,2,0.5,{R},0 0 100,2\n", "different times"),
        "nonrot": (good + "1,1,1,0.5,2 0 0 0 1 0 0 0 1,0 0 100,1\n", "not a rotation"),
        "ids": (good + f"1.5,1,1,0.5,{R},0 0 100,1\n", "integers"),
    }
    for name, (text, needle) in cases.items():
        p = tmp_path / f"{name}.csv"
        p.write_text(text)
        with pytest.raises(FloseInputError) as ei:
            read_results_csv(p)
        assert needle in str(ei.value) and str(p) in str(ei.value), name
    with pytest.raises(FloseInputError, match="not found"):
        read_results_csv(tmp_path / "missing.csv")
    with pytest.raises(FloseInputError, match="one time per image"):
        e = _ests(2)
        write_results_csv(tmp_path / "x.csv", [e[0], Estimate(e[0].scene_id, e[0].im_id, 2, 1, e[0].R, e[0].t, 99.0)])


def test_camera_errors():
    with pytest.raises(FloseInputError, match="depth_scale missing"):
        parse_camera({"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1]}, "scene_camera.json")
    with pytest.raises(FloseInputError, match="cam_K has 6 values"):
        parse_camera({"cam_K": [500, 0, 320, 0, 500, 240], "depth_scale": 1}, "scene_camera.json")
    with pytest.raises(FloseInputError, match="pinhole"):
        parse_camera({"cam_K": [500, 0, 320, 0, 500, 240, 1, 0, 1], "depth_scale": 1}, "scene_camera.json")
    c = parse_camera({"cam_K": [500, 0, 320, 0, 500, 240, 0, 0, 1], "depth_scale": 0.1}, "x")
    assert c.width == 640 and c.height == 480 and c.depth_scale == 0.1


def test_depth_must_be_16bit(tmp_path):
    p8 = tmp_path / "d8.png"
    Image.fromarray(np.full((4, 5), 100, np.uint8)).save(p8)
    with pytest.raises(FloseInputError, match="16-bit"):
        read_depth(p8, 1.0)
    p16 = tmp_path / "d16.png"
    Image.fromarray(np.full((4, 5), 1234, np.uint16)).save(p16)
    d = read_depth(p16, 0.1)
    assert d.dtype == np.float32 and abs(d[0, 0] - 123.4) < 1e-3


def test_detections_rle(tmp_path):
    from pycocotools import mask as mu

    m = np.zeros((30, 40), np.uint8)
    m[5:12, 7:20] = 1
    rle = mu.encode(np.asfortranarray(m))
    det = [{"scene_id": 2, "image_id": 3, "category_id": 5, "score": 0.9, "bbox": [7, 5, 13, 7],
            "segmentation": {"size": [30, 40], "counts": rle["counts"].decode()}, "time": 0.1}]
    # uncompressed RLE (column-major run lengths) as BOP also ships
    flat = m.flatten(order="F")
    runs, cur, n = [], 0, 0
    for v in flat:
        if v != cur:
            runs.append(n)
            cur, n = v, 0
        n += 1
    runs.append(n)
    det.append({"scene_id": 2, "image_id": 3, "category_id": 6, "score": 0.5, "bbox": [7, 5, 13, 7],
                "segmentation": {"size": [30, 40], "counts": runs}})
    p = tmp_path / "dets.json"
    p.write_text(json.dumps(det))
    d = read_detections(p)[(2, 3)]
    assert len(d) == 2
    assert (d[0].mask == m.astype(bool)).all() and (d[1].mask == m.astype(bool)).all()
    p.write_text(json.dumps([{"scene_id": 1}]))
    with pytest.raises(FloseInputError, match="entry 0"):
        read_detections(p)


def test_malformed_json_names_file(tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "models_info.json").write_text('{"1": {"diameter": 10,}')
    ds = BopDataset(tmp_path)
    with pytest.raises(FloseInputError) as ei:
        ds.models_info
    assert "models_info.json" in str(ei.value) and "line 1" in str(ei.value)


def test_mesh_without_faces_rejected(tmp_path):
    from flose.io.mesh import load_mesh

    p = tmp_path / "pc.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(FloseInputError, match="no faces"):
        load_mesh(p)


def test_atomic_writes_get_normal_permissions(tmp_path):
    import os
    import stat

    from flose.io.files import atomic_write_bytes

    atomic_write_bytes(tmp_path / "a.bin", b"x")
    um = os.umask(0)
    os.umask(um)
    assert stat.S_IMODE((tmp_path / "a.bin").stat().st_mode) == 0o666 & ~um
