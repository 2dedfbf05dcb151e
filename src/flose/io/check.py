"""``flose check``: validate a BOP dataset (and optionally a results CSV), collecting every problem.

Each problem is one line ``<file>: <problem> (fix: ...)``. Checks: required files and keys (via the
readers, which raise FloseInputError), image sizes against K, K plausibility, depth PNGs 16-bit,
units (GT depth vs sensor depth, model size vs diameter: mm, not m), masks vs scene_gt_info counts,
results ids present in the dataset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv
from flose.io.files import read_json, read_mask


@dataclass
class CheckReport:
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def count(self, what: str, n: int = 1):
        self.checked[what] = self.checked.get(what, 0) + n


def _guard(report: CheckReport, fn, *a, **k):
    try:
        return fn(*a, **k)
    except FloseInputError as exc:
        report.problems.append(str(exc))
        return None


def check_models(ds: BopDataset, report: CheckReport, max_models: int | None = None) -> None:
    info = _guard(report, lambda: ds.models_info)
    if info is None:
        return
    for oid in sorted(info)[:max_models]:
        m = _guard(report, ds.model, oid)
        if m is None:
            continue
        report.count("models")
        p = ds.model_path(oid)
        ext = m.vertices.max(0) - m.vertices.min(0)
        diag = float(np.linalg.norm(ext))
        d = info[oid].diameter
        if d < 5.0:
            report.problems.append(f"{ds.models_dir / 'models_info.json'}: obj {oid}: diameter {d:.4g} looks like metres, "
                                   f"not mm (fix: diameters in mm, x 1000)")
        if diag < 5.0:
            report.problems.append(f"{p}: model extent {diag:.4g} looks like metres, not mm (fix: scale the mesh by 1000)")
        if not (0.5 * d <= diag <= 2.0 * d):
            report.problems.append(f"{p}: bbox diagonal {diag:.1f} disagrees with models_info diameter {d:.1f} "
                                   f"(fix: recompute models_info.json diameter in mm)")
        centre = (m.vertices.max(0) + m.vertices.min(0)) / 2
        if np.linalg.norm(centre) > 0.1 * d:
            report.warnings.append(f"{p}: origin is {np.linalg.norm(centre):.1f} mm from the bbox centre (BOP models are centred)")
        if int(m.faces.max()) >= len(m.vertices):
            report.problems.append(f"{p}: face index out of range (fix: re-export the mesh)")


def check_split(ds: BopDataset, split: str, report: CheckReport, max_images: int | None = 20) -> None:
    scenes = _guard(report, ds.scene_ids, split)
    if not scenes:
        if scenes is not None:
            report.problems.append(f"{ds.root / split}: no scene folders (fix: BOP scenes are 6-digit folders)")
        return
    info = _guard(report, lambda: ds.models_info) or {}
    n_seen = 0
    for sc in scenes:
        sd = ds.scene_dir(split, sc)
        cams = _guard(report, ds.scene_cameras, split, sc)
        gts = _guard(report, ds.scene_gt, split, sc) if (sd / "scene_gt.json").is_file() else {}
        if cams is None:
            continue
        report.count("scenes")
        if not (sd / "scene_gt.json").is_file():
            report.warnings.append(f"{sd / 'scene_gt.json'}: missing (fine for inference-only data; evaluation needs it)")
        if gts and (sd / "scene_gt_info.json").is_file() is False:
            report.warnings.append(f"{sd / 'scene_gt_info.json'}: missing (visib_fract unknown)")
        for im_id in sorted(cams):
            if gts and im_id not in gts:
                report.problems.append(f"{sd / 'scene_gt.json'}: image {im_id} listed in scene_camera.json but not here")
            for g in (gts or {}).get(im_id, []):
                if info and g.obj_id not in info:
                    report.problems.append(f"{sd / 'scene_gt.json'}: image {im_id}: obj_id {g.obj_id} not in models_info.json")
                if not _is_rot(g.R):
                    report.problems.append(f"{sd / 'scene_gt.json'}: image {im_id} gt {g.gt_id}: cam_R_m2c is not a rotation")
        for im_id in sorted(cams)[: (max_images if max_images else None)]:
            if max_images is not None and n_seen >= max_images:
                break
            n_seen += 1
            _check_frame(ds, split, sc, im_id, (gts or {}).get(im_id, []), info, report)


def _is_rot(R):
    return np.abs(R @ R.T - np.eye(3)).max() < 1e-2 and np.linalg.det(R) > 0


def _check_frame(ds, split, sc, im_id, gts, info, report):
    sd = ds.scene_dir(split, sc)
    fr = _guard(report, ds.frame, split, sc, im_id, True, True, None)
    if fr is None:
        return
    report.count("images")
    K, cam = fr.camera.K, fr.camera
    if fr.rgb is not None and fr.rgb.shape[:2] != fr.depth.shape:
        report.problems.append(f"{sd}/rgb/{im_id:06d}: RGB {fr.rgb.shape[:2]} and depth {fr.depth.shape} sizes differ")
    H, W = fr.depth.shape
    if not (0.3 * W < K[0, 2] < 0.7 * W and 0.3 * H < K[1, 2] < 0.7 * H):
        report.warnings.append(f"{sd / 'scene_camera.json'}: image {im_id}: principal point ({K[0,2]:.1f},{K[1,2]:.1f}) far from the centre of a {W}x{H} image")
    if not (0.3 * W < K[0, 0] < 10 * W):
        report.problems.append(f"{sd / 'scene_camera.json'}: image {im_id}: fx = {K[0,0]:.1f} implausible for width {W} "
                               f"(fix: cam_K in pixels, row-major)")
    valid = fr.depth[fr.depth > 0]
    if valid.size == 0:
        report.problems.append(f"{sd}/depth/{im_id:06d}.png: no valid depth")
        return
    med = float(np.median(valid))
    if med < 50 or med > 20000:
        report.problems.append(f"{sd}/depth/{im_id:06d}.png: median depth {med:.3g} mm is implausible "
                               f"(fix: depth_scale in scene_camera.json; depth_mm = png * depth_scale, now {cam.depth_scale})")
    # GT translation vs sensor depth: the median depth inside each visible mask (else around the projected centre)
    # against the GT t_z; the visible surface lies within a radius in front of the centre, so the ratio is ~1
    ratios = []
    for g in gts:
        if g.t[2] <= 0:
            report.problems.append(f"{sd / 'scene_gt.json'}: image {im_id} gt {g.gt_id}: object behind the camera (t_z = {g.t[2]:.1f})")
            continue
        pm = sd / "mask_visib" / f"{im_id:06d}_{g.gt_id:06d}.png"
        m = _guard(report, read_mask, pm, (H, W)) if pm.is_file() else None
        z = None
        if m is not None:
            inside = fr.depth[m & (fr.depth > 0)]
            if inside.size >= 16:
                z = float(np.median(inside))
        if z is None:
            u, v = (K @ g.t)[:2] / g.t[2]
            ui, vi = int(round(u)), int(round(v))
            if 0 <= ui < W and 0 <= vi < H:
                win = fr.depth[max(vi - 3, 0): vi + 4, max(ui - 3, 0): ui + 4]
                win = win[win > 0]
                z = float(np.median(win)) if win.size else None
        if z is not None:
            ratios.append((z / g.t[2], z, g))
        if m is not None and g.px_count_visib is not None and abs(int(m.sum()) - int(g.px_count_visib)) > max(3, 0.02 * g.px_count_visib):
            report.problems.append(f"{pm}: {int(m.sum())} px but scene_gt_info px_count_visib = {g.px_count_visib}")
    if ratios:
        ratio, z, g = sorted(ratios, key=lambda x: x[0])[len(ratios) // 2]  # the image's median instance
        if not DEPTH_TZ_RATIO[0] <= ratio <= DEPTH_TZ_RATIO[1]:
            if g.t[2] < 20.0:
                report.problems.append(f"{sd / 'scene_gt.json'}: image {im_id}: GT t_z {g.t[2]:.4g} looks like metres "
                                       f"(sensor depth {z:.1f} mm) (fix: cam_t_m2c in mm)")
            else:
                src = _depth_scale_source(ds, sd, im_id)
                report.problems.append(
                    f"{src}: image {im_id}: depth_scale {cam.depth_scale:g} looks wrong (units disagree): the depth inside the GT masks is "
                    f"{z:.1f} mm but the GT t_z is {g.t[2]:.1f} mm (ratio {ratio:.3g}; {sd}/depth/{im_id:06d}.png) "
                    f"(fix: depth_mm = png * depth_scale; try depth_scale {10.0 ** round(np.log10(cam.depth_scale / ratio)):g})")


#: The median sensor depth inside an instance's visible mask over its GT t_z must lie in this range (10x off: wrong
#: depth_scale).
DEPTH_TZ_RATIO = (0.4, 2.5)


def _depth_scale_source(ds: BopDataset, sd: Path, im_id: int) -> Path:
    """The file that gives image ``im_id`` its depth_scale: scene_camera.json, or the dataset's camera.json."""
    p = sd / "scene_camera.json"
    try:
        entry = read_json(p, "scene_camera.json").get(str(im_id), {})
    except (FloseInputError, AttributeError):
        return p
    if isinstance(entry, dict) and "depth_scale" not in entry and (ds.root / "camera.json").is_file():
        return ds.root / "camera.json"
    return p


def check_results(ds: BopDataset, results: str | Path, split: str, report: CheckReport) -> None:
    ests = _guard(report, read_results_csv, results)
    if ests is None:
        return
    report.count("estimates", len(ests))
    known = {}
    for sc in _guard(report, ds.scene_ids, split) or []:
        g = _guard(report, ds.scene_gt, split, sc) or {}
        known[sc] = {im: {x.obj_id for x in lst} for im, lst in g.items()}
    info = _guard(report, lambda: ds.models_info) or {}
    bad = 0
    for e in ests:
        msg = None
        if e.scene_id not in known:
            msg = f"scene {e.scene_id} not in split {split}"
        elif e.im_id not in known[e.scene_id]:
            msg = f"scene {e.scene_id} image {e.im_id} not in the dataset"
        elif info and e.obj_id not in info:
            msg = f"obj_id {e.obj_id} not in models_info.json"
        if msg:
            bad += 1
            if bad <= 20:
                report.problems.append(f"{results}: {msg} (fix: results must use the dataset's ids)")
    if bad > 20:
        report.problems.append(f"{results}: ... and {bad - 20} more rows with unknown ids")


def check_dataset(root: str | Path, splits: list[str] | None = None, results: str | Path | None = None,
                  max_images: int | None = 20) -> CheckReport:
    report = CheckReport()
    try:
        ds = BopDataset(root)
    except FloseInputError as exc:
        report.problems.append(str(exc))
        return report
    check_models(ds, report)
    if splits is None:
        splits = sorted(p.name for p in ds.root.iterdir() if p.is_dir() and not p.name.startswith("models")
                        and any(c.is_dir() and c.name.isdigit() for c in p.iterdir()))
    for s in splits:
        check_split(ds, s, report, max_images=max_images)
    tp = ds.root / "test_targets_bop19.json"
    if tp.is_file():
        tg = _guard(report, ds.targets)
        if tg and "test" in splits:
            scenes = set(_guard(report, ds.scene_ids, "test") or [])
            for t in tg:
                if t.scene_id not in scenes:
                    report.problems.append(f"{tp}: target scene {t.scene_id} has no folder in test/")
                    break
    if results is not None:
        check_results(ds, results, splits[0] if splits else "test", report)
    return report
