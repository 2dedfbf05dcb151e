"""Synthetic BOP datasets (flose.synth): format, annotation consistency, sensor realism, determinism."""

import json

import numpy as np
import pytest
import trimesh

from tests.helpers.paths import shared_path
from flose.errors import FloseInputError
from flose.geometry.render import Renderer
from flose.io.bop import BopDataset
from flose.io.files import encode_png
from flose.synth import SynthConfig, builtin_objects, generate_dataset
SPLITS = ("train_pbr", "test")


def small_config(**kw) -> SynthConfig:
    return SynthConfig(width=320, height=240, **kw)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "ds"
    stats = generate_dataset(root, scenes=1, images_per_scene=2, seed=0, splits=SPLITS, config=small_config(),
                             progress=False)
    return root, stats


def _frames(ds, masks="both"):
    for split in SPLITS:
        for sc in ds.scene_ids(split):
            for im in ds.image_ids(split, sc):
                yield split, sc, im, ds.frame(split, sc, im, masks=masks)


def _mask_bbox(m):
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def test_stats_and_layout(synth):
    root, stats = synth
    assert set(stats["splits"]) == set(SPLITS)
    for s in stats["splits"].values():
        assert s["images"] == 2 and s["scenes"] == 1 and s["images_per_second"] > 0 and s["seconds"] > 0
    assert stats["images"] == 4
    cam = json.loads((root / "camera.json").read_text())
    assert set(cam) == {"cx", "cy", "depth_scale", "fx", "fy", "height", "width"}
    assert (cam["width"], cam["height"], cam["depth_scale"]) == (320, 240, 0.1)
    sd = root / "train_pbr" / "000000"
    assert (sd / "rgb" / "000000.jpg").is_file() and (root / "test" / "000000" / "rgb" / "000000.png").is_file()
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        assert (sd / name).is_file()
    info = json.loads((sd / "scene_gt_info.json").read_text())
    keys = {"bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract"}
    assert all(set(e) == keys for lst in info.values() for e in lst)
    scam = json.loads((sd / "scene_camera.json").read_text())
    assert all(len(e["cam_R_w2c"]) == 9 and len(e["cam_t_w2c"]) == 3 and len(e["cam_K"]) == 9 for e in scam.values())
    assert not list(root.rglob("*.tmp")), "temporary files left behind"


def test_loads_with_bop_dataset(synth):
    root, _ = synth
    ds = BopDataset(root)
    assert ds.obj_ids() == list(range(1, 8))
    K = small_config().intrinsics()
    n = 0
    for split, sc, im, fr in _frames(ds):
        n += 1
        assert fr.camera.width == 320 and fr.camera.height == 240 and fr.camera.depth_scale == 0.1
        assert np.allclose(fr.camera.K, K)
        assert fr.rgb.shape == (240, 320, 3) and fr.rgb.dtype == np.uint8
        assert fr.depth.shape == (240, 320) and fr.depth.dtype == np.float32
        assert len(fr.gts) >= 2, "every image shows at least two annotated objects"
        assert set(fr.masks) == set(fr.masks_visib) == {g.gt_id for g in fr.gts}
        for g in fr.gts:
            assert g.obj_id in ds.obj_ids() and g.t[2] > 0, "every object centre is in front of the camera"
            assert np.allclose(g.R @ g.R.T, np.eye(3), atol=1e-9)
        # the objects of an image are in realistic range and mostly inside the image
        uv = np.array([K @ g.t / g.t[2] for g in fr.gts])[:, :2]
        inside = ((uv[:, 0] >= 0) & (uv[:, 0] < 320) & (uv[:, 1] >= 0) & (uv[:, 1] < 240)).mean()
        assert inside >= 0.5
        assert all(300 < g.t[2] < 1600 for g in fr.gts)
        assert sum(int(fr.masks_visib[g.gt_id].sum()) > 0 for g in fr.gts) >= 2
        ds.model(fr.gts[0].obj_id)
    assert n == 4


def test_scene_is_one_arrangement_many_views(synth):
    root, _ = synth
    ds = BopDataset(root)
    for split in SPLITS:
        scam = json.loads((root / split / "000000" / "scene_camera.json").read_text())
        gts = ds.scene_gt(split, 0)
        world = {}
        for im, lst in gts.items():
            Rw = np.array(scam[str(im)]["cam_R_w2c"]).reshape(3, 3)
            tw = np.array(scam[str(im)]["cam_t_w2c"])
            for g in lst:  # model -> world = (w2c)^-1 o m2c
                world.setdefault(g.gt_id, []).append((Rw.T @ g.R, Rw.T @ (g.t - tw), g.obj_id))
        for poses in world.values():
            R0, t0, o0 = poses[0]
            for R, t, o in poses[1:]:
                assert o == o0 and np.allclose(R, R0, atol=1e-9) and np.allclose(t, t0, atol=1e-6)
        cams = [np.array(e["cam_t_w2c"]) for e in scam.values()]
        assert np.linalg.norm(cams[0] - cams[1]) > 1.0, "the camera moves between the views"


def test_gt_info_matches_masks(synth):
    root, _ = synth
    ds = BopDataset(root)
    for split, sc, im, fr in _frames(ds):
        info = json.loads((root / split / f"{sc:06d}" / "scene_gt_info.json").read_text())[str(im)]
        assert len(info) == len(fr.gts)
        for g, e in zip(fr.gts, info):
            m, mv = fr.masks[g.gt_id], fr.masks_visib[g.gt_id]
            assert not (mv & ~m).any(), "mask_visib is inside mask"
            assert e["px_count_all"] == int(m.sum())
            assert e["px_count_visib"] == int(mv.sum())
            assert e["px_count_valid"] == int((m & (fr.depth > 0)).sum())
            assert e["visib_fract"] == pytest.approx(e["px_count_visib"] / e["px_count_all"] if e["px_count_all"] else 0.0)
            assert e["bbox_visib"] == _mask_bbox(mv)
            mb = _mask_bbox(m)
            bo = e["bbox_obj"]
            if mb[0] < 0:
                continue
            # bbox_obj covers the whole silhouette (also outside the image for truncated objects)
            assert bo[0] <= mb[0] and bo[1] <= mb[1]
            assert bo[0] + bo[2] >= mb[0] + mb[2] and bo[1] + bo[3] >= mb[1] + mb[3]
            if mb[0] > 0 and mb[1] > 0 and mb[0] + mb[2] < 319 and mb[1] + mb[3] < 239:
                assert bo == mb
            assert g.visib_fract == e["visib_fract"] and g.px_count_visib == e["px_count_visib"]


def test_depth_agrees_with_gt_render_and_visibility_rule(synth):
    root, _ = synth
    ds = BopDataset(root)
    ren = Renderer([ds.model(o) for o in ds.obj_ids()])
    zeros_in_masks = 0
    noisy = 0
    checked = 0
    for split, sc, im, fr in _frames(ds):
        K, H, W = fr.camera.K, fr.camera.height, fr.camera.width
        ys, xs = np.mgrid[0:H, 0:W]
        rn = np.sqrt(((xs - K[0, 2]) / K[0, 0]) ** 2 + ((ys - K[1, 2]) / K[1, 1]) ** 2 + 1).astype(np.float32)
        for g in fr.gts:
            d_gt = ren.render_depth(g.obj_id, g.R, g.t, K, W, H)
            m, mv = fr.masks[g.gt_id], fr.masks_visib[g.gt_id]
            # the silhouette mask is the re-rendered silhouette
            assert (m != (d_gt > 0)).sum() <= max(2, 0.002 * m.sum())
            sel = mv & (fr.depth > 0) & (d_gt > 0)
            if sel.sum() < 50:
                continue
            dz = fr.depth[sel] - d_gt[sel]
            assert np.median(np.abs(dz)) < 3.0, f"{split} {sc} {im} gt {g.gt_id}: median |dz| {np.median(np.abs(dz))}"
            noisy += int((np.abs(dz) > 0.05).sum())
            checked += int(sel.sum())
            zeros_in_masks += int((m & (fr.depth == 0)).sum())
            # BOP 2019 visibility: silhouette pixels whose sensor distance is at most 15 mm in front of the
            # object's, or without sensor depth
            vis = (d_gt > 0) & ((d_gt * rn - fr.depth * rn <= 15.0) | (fr.depth == 0))
            assert (vis != mv).sum() <= max(2, 0.002 * m.sum())
    assert checked > 1000
    assert zeros_in_masks > 0, "the sensor drops some depth on the objects"
    assert noisy > 0.5 * checked, "depth is noisy, not the clean render"


def test_rgb_looks_like_an_image(synth):
    root, _ = synth
    ds = BopDataset(root)
    for split, sc, im, fr in _frames(ds, masks=None):
        assert fr.rgb.std() > 10 and 20 < fr.rgb.mean() < 235
        assert len(np.unique(fr.rgb.reshape(-1, 3), axis=0)) > 500


def test_targets_respect_min_visibility(synth):
    root, _ = synth
    ds = BopDataset(root)
    targets = ds.targets("test")
    assert targets, "some instances are visible enough"
    expected = {}
    for im, gts in ds.scene_gt("test", 0).items():
        for g in gts:
            if g.visib_fract >= 0.3:
                expected[(0, im, g.obj_id)] = expected.get((0, im, g.obj_id), 0) + 1
    assert {(t.scene_id, t.im_id, t.obj_id): t.inst_count for t in targets} == expected
    raw = json.loads((root / "test_targets_bop19.json").read_text())
    assert all(set(e) == {"im_id", "inst_count", "obj_id", "scene_id"} for e in raw)


def test_symmetries_in_models_info(synth):
    root, _ = synth
    info = json.loads((root / "models" / "models_info.json").read_text())
    ds = BopDataset(root)
    n_sym = 0
    for model, sym in builtin_objects():
        e = info[str(model.obj_id)]
        assert e["diameter"] > 5 and all(k in e for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z"))
        if sym.is_symmetric:
            n_sym += 1
            assert "symmetries_discrete" in e or "symmetries_continuous" in e
            assert ds.models_info[model.obj_id].symmetries.is_symmetric
    assert n_sym >= 1


def test_deterministic(synth, tmp_path):
    root, _ = synth
    # sub-seeds depend on (seed, split, scene, image) only: the test split alone comes out identical
    again = tmp_path / "again"
    generate_dataset(again, scenes=1, images_per_scene=2, seed=0, splits=("test",), config=small_config(), progress=False)
    for rel in ("test/000000/scene_gt.json", "test/000000/scene_gt_info.json", "test/000000/depth/000001.png",
                "test/000000/rgb/000000.png", "test/000000/mask_visib/000000_000000.png", "models/models_info.json"):
        assert (root / rel).read_bytes() == (again / rel).read_bytes(), rel
    other = tmp_path / "other"
    generate_dataset(other, scenes=1, images_per_scene=1, seed=1, splits=("test",), config=small_config(), progress=False)
    a = json.loads((root / "test/000000/scene_gt.json").read_text())["0"]
    b = json.loads((other / "test/000000/scene_gt.json").read_text())["0"]
    assert a != b
    assert (root / "test/000000/depth/000000.png").read_bytes() != (other / "test/000000/depth/000000.png").read_bytes()
    # different splits get different scenes
    tr = json.loads((root / "train_pbr/000000/scene_gt.json").read_text())["0"]
    assert tr != a


def test_user_models_dir_lmo(tmp_path):
    src = shared_path("data", "real", "lmo", "models")
    out = tmp_path / "lmo_synth"
    generate_dataset(out, models_dir=src, scenes=1, images_per_scene=1, seed=3, splits=("test",),
                     config=small_config(objects_per_image=(2, 3)), progress=False)
    ds = BopDataset(out)
    ref = BopDataset(src.parent)
    assert ds.obj_ids() == ref.obj_ids()
    for o in ds.obj_ids():
        assert ds.models_info[o].diameter == ref.models_info[o].diameter
        assert (out / "models" / f"obj_{o:06d}.ply").read_bytes() == (src / f"obj_{o:06d}.ply").read_bytes()
    fr = ds.frame("test", 0, 0, masks="both")
    assert len(fr.gts) >= 2 and all(g.obj_id in ref.obj_ids() for g in fr.gts)
    assert sum(int(m.sum()) for m in fr.masks_visib.values()) > 100


def test_builtin_selection_writes_the_hard_objects(tmp_path):
    out = tmp_path / "all"
    generate_dataset(out, builtin="all", scenes=1, images_per_scene=1, seed=4, splits=("test",),
                     config=small_config(objects_per_image=(6, 8)), progress=False)
    ds = BopDataset(out)
    assert ds.obj_ids() == list(range(1, 9))  # the default 1-7 plus the label_can, 8
    assert json.loads((out / "synth_config.json").read_text())["models"] == "builtin:1,2,3,4,5,6,7,8"
    assert {g.obj_id for g in ds.frame("test", 0, 0).gts} <= set(range(1, 9))
    two = tmp_path / "two"
    generate_dataset(two, builtin="5,8", scenes=1, images_per_scene=1, splits=("test",), config=small_config(),
                     progress=False)
    assert BopDataset(two).obj_ids() == [5, 8]
    with pytest.raises(FloseInputError, match="catalogue"):
        generate_dataset(tmp_path / "bad", builtin="9", scenes=1, images_per_scene=1, progress=False)
    with pytest.raises(FloseInputError, match="one of them"):
        generate_dataset(tmp_path / "bad2", models_dir=out / "models", builtin="all", progress=False)


def test_user_models_without_info_and_in_metres(tmp_path):
    good = tmp_path / "good"
    good.mkdir()
    trimesh.creation.box(extents=(60.0, 40.0, 80.0)).export(good / "obj_000003.ply")
    out = tmp_path / "out"
    generate_dataset(out, models_dir=good, scenes=1, images_per_scene=1, splits=("test",), config=small_config(),
                     progress=False)
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert list(info) == ["3"] and info["3"]["diameter"] == pytest.approx(np.linalg.norm([60, 40, 80]))

    metres = tmp_path / "metres"
    metres.mkdir()
    trimesh.creation.box(extents=(0.06, 0.04, 0.08)).export(metres / "obj_000001.ply")
    with pytest.raises(FloseInputError) as exc:
        generate_dataset(tmp_path / "bad", models_dir=metres, scenes=1, images_per_scene=1, progress=False)
    msg = str(exc.value)
    assert "obj_000001.ply" in msg and "1000" in msg and "\n" not in msg
    # models_info.json in mm does not hide a mesh in metres
    (metres / "models_info.json").write_text(json.dumps({"1": {"diameter": 108.0}}))
    with pytest.raises(FloseInputError, match="1000"):
        generate_dataset(tmp_path / "bad2", models_dir=metres, scenes=1, images_per_scene=1, progress=False)
    with pytest.raises(FloseInputError):
        generate_dataset(tmp_path / "bad3", models_dir=tmp_path / "missing", progress=False)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FloseInputError, match="obj_"):
        generate_dataset(tmp_path / "bad4", models_dir=empty, progress=False)


def test_bad_config_is_a_user_error(tmp_path):
    with pytest.raises(FloseInputError, match="depth_scale"):
        generate_dataset(tmp_path / "x", config=SynthConfig(depth_scale=0.0), progress=False)
    with pytest.raises(FloseInputError, match="objects_per_image"):
        generate_dataset(tmp_path / "x", config=SynthConfig(objects_per_image=(4, 2)), progress=False)
    with pytest.raises(FloseInputError):
        generate_dataset(tmp_path / "x", scenes=0, progress=False)


def test_png_encoder_round_trips():
    from PIL import Image
    import io

    rng = np.random.default_rng(0)
    for img in (rng.integers(0, 65535, (7, 9)).astype(np.uint16), rng.integers(0, 255, (5, 6, 3)).astype(np.uint8),
                rng.integers(0, 255, (4, 3)).astype(np.uint8), rng.random((6, 5)) > 0.5):
        with Image.open(io.BytesIO(encode_png(img, 1))) as im:
            back = np.array(im)
        want = img.astype(np.uint8) * 255 if img.dtype == bool else img
        assert back.dtype == want.dtype and np.array_equal(back, want)


def test_existing_split_is_not_mixed(tmp_path):
    out = tmp_path / "ds"
    cfg = small_config(objects_per_image=(2, 2), distractors_per_image=(0, 0))
    generate_dataset(out, scenes=2, images_per_scene=1, splits=("val",), config=cfg, progress=False)
    with pytest.raises(FloseInputError, match="overwrite"):
        generate_dataset(out, scenes=1, images_per_scene=1, splits=("val",), config=cfg, progress=False)
    generate_dataset(out, scenes=1, images_per_scene=1, splits=("val",), config=cfg, progress=False, overwrite=True)
    assert BopDataset(out).scene_ids("val") == [0]
    assert not (out / "test_targets_bop19.json").exists()
