"""Dataset-level BOP 2019 evaluation: results CSV + BOP dataset -> scores (the ``flose evaluate`` command).

Glue only: reading files, rendering for VSD, and calling the pure functions of
:mod:`flose.eval.metrics` and :mod:`flose.eval.bop19`, whose docstrings state the toolkit semantics.

Choices that make the numbers equal the official toolkit's:
* models from ``models_eval/`` when the dataset has it (BOP evaluates on those), all vertices;
* test depth as ``float32(png) * depth_scale``; image width from the depth image (MSPD scaling);
* VSD renders sample the ray through ``(x + 0.5, y + 0.5)`` for pixel (x, y), as the toolkit's
  OpenGL renderer does (``pixel_offset=0.5``), rendered only inside the projected bounding sphere;
* the GT render of an instance is cached across the estimates compared with it.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from flose.conventions import VSD_DELTA_MM, VSD_TAUS
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv
from flose.io.files import read_depth
from flose.types import Estimate
from flose.eval import bop19, metrics
from flose.eval.pose_errors import calc_pose_errors_batch
from flose.errors import FloseInputError
from flose.geometry.camera import sphere_bbox
from flose.geometry.render import Renderer
from flose.geometry.symmetry import symmetry_transformations

#: The toolkit's renderer samples pixel (x, y) at (x + 0.5, y + 0.5) in K's coordinates.
BOP_RENDER_PIXEL_OFFSET = 0.5


class _DepthRenderer:
    """``render_depth(R, t) -> (depth crop, (x0, y0))`` for one object and camera, with a small pose cache."""

    def __init__(self, renderer: Renderer, obj_id: int, K, width: int, height: int, radius: float):
        self.r, self.obj_id, self.K, self.W, self.H, self.radius = renderer, obj_id, K, width, height, radius
        self.cache: dict[bytes, tuple] = {}

    def __call__(self, R, t):
        key = np.asarray(R, dtype=np.float64).tobytes() + np.asarray(t, dtype=np.float64).tobytes()
        hit = self.cache.get(key)
        if hit is not None:
            return hit
        win = sphere_bbox(np.asarray(t, dtype=np.float64), self.radius, self.K, self.W, self.H)
        if win is None:
            out = (np.zeros((1, 1), np.float32), (0, 0))
        else:
            d = self.r.render_depth(self.obj_id, R, t, self.K, self.W, self.H, window=win,
                                    pixel_offset=BOP_RENDER_PIXEL_OFFSET)
            out = (d, (win[0], win[1]))
        if len(self.cache) < 64:
            self.cache[key] = out
        return out


def average_time_per_image(estimates: list[Estimate]) -> float:
    """BOP ``bop19_average_time_per_image``: mean over images of the per-image time; -1 if any time < 0."""
    times = {}
    for e in estimates:
        if e.time < 0:
            return -1.0
        times[(e.scene_id, e.im_id)] = e.time
    return float(np.mean(list(times.values()))) if times else -1.0


def evaluate_results(
    dataset: str | Path,
    split: str,
    results: str | Path | list[Estimate],
    targets_filename: str = "test_targets_bop19.json",
    progress: bool = True,
    return_details: bool = False,
    n_top: int = -1,
    visib_gt_min: float = -1.0,
    vsd: bool = True,
    images: set | None = None,
) -> dict:
    """Score estimates (a results CSV path or a list of :class:`Estimate`) on ``dataset/split``.

    Returns the :func:`flose.eval.bop19.compute_scores` dict plus ``bop19_average_time_per_image``,
    ``num_images``, ``unknown_estimates`` (rows whose image/object is not a target: ignored, as
    BOP does) and, with ``return_details``, ``details``: per evaluated estimate and GT of the same
    object, the raw errors ``{scene_id, im_id, obj_id, est_id, gt_id, score, mssd, mspd, vsd}``.
    ``images``: a set of ``(scene_id, im_id)`` to score on (targets of other images are dropped, so a run on
    part of a split is not counted as missing the rest; not the BOP protocol, for benchmarks on subsets).
    """
    root = Path(dataset)
    ds = BopDataset(root, models_dir="models_eval" if (root / "models_eval" / "models_info.json").is_file() else None)
    ests = read_results_csv(results) if not isinstance(results, list) else results
    # a named targets file must exist (a misspelt name would otherwise score every GT instance)
    targets = ds.targets(split, targets_filename, required=targets_filename != "test_targets_bop19.json")
    if images is not None:
        targets = [t for t in targets if (t.scene_id, t.im_id) in images]
    if not targets:
        raise FloseInputError(root / targets_filename, "no targets", "list the instances to evaluate")
    info = ds.models_info
    tgt_objs = defaultdict(dict)
    for t in targets:
        tgt_objs[(t.scene_id, t.im_id)][t.obj_id] = t.inst_count
    missing = sorted({t.obj_id for t in targets} - set(info))
    if missing:
        raise FloseInputError(ds.models_dir / "models_info.json", f"target objects {missing} have no model info",
                              "evaluation needs every target object's model")

    # est_id = position among the estimates of the same (scene, im, obj) in file order
    per_key: dict[tuple, list[tuple[int, Estimate]]] = defaultdict(list)
    unknown = 0
    for e in ests:
        key = (e.scene_id, e.im_id, e.obj_id)
        lst = per_key[key]
        lst.append((len(lst), e))
        if e.obj_id not in tgt_objs.get((e.scene_id, e.im_id), {}):
            unknown += 1
    # the selection (top inst_count by score, stable) is done before computing errors, as the toolkit does
    selected = {}
    for (sc, im), objs in tgt_objs.items():
        for o, cnt in objs.items():
            lst = per_key.get((sc, im, o), [])
            order = sorted(lst, key=lambda p: -p[1].score)  # stable: file order on ties
            k = cnt if n_top == -1 else (len(order) if n_top == 0 else n_top)
            selected[(sc, im, o)] = order[:k]

    obj_cache = {}

    def obj_data(o):
        if o not in obj_cache:
            m = ds.model(o)
            Rs, ts = symmetry_transformations(info[o].symmetries)
            pts = m.vertices
            obj_cache[o] = dict(pts=pts, Rs=Rs, ts=ts, support=metrics.mssd_support_points(pts),
                                radius=float(np.linalg.norm(pts, axis=1).max()), diameter=info[o].diameter)
        return obj_cache[o]

    renderer = Renderer([]) if vsd else None
    gt_records, est_records, details = [], [], []
    widths = {}
    images = sorted(tgt_objs)
    it = images
    if progress:
        from tqdm import tqdm

        it = tqdm(images, desc="evaluating", unit="img")
    for sc, im in it:
        gts = ds.scene_gt(split, sc).get(im)
        if gts is None:
            raise FloseInputError(ds.scene_dir(split, sc) / "scene_gt.json", f"target image {im} has no GT", "check the targets file")
        cam = ds.scene_cameras(split, sc)[im]
        depth = None
        if vsd:
            p = ds.find_image(ds.scene_dir(split, sc), "depth", im)
            if p is None:
                raise FloseInputError(ds.scene_dir(split, sc) / "depth" / f"{im:06d}.png", "depth image not found",
                                      "VSD needs the test depth (or evaluate with vsd=False)")
            depth = read_depth(p, cam.depth_scale)
            H, W = depth.shape
        else:
            W, H = cam.width, cam.height
        widths[sc] = W
        for g in gts:
            vf = g.visib_fract if g.visib_fract is not None else 1.0
            gt_records.append(bop19.GTRecord(sc, im, g.gt_id, g.obj_id, float(vf)))
        for o in tgt_objs[(sc, im)]:
            sel = selected[(sc, im, o)]
            if not sel:
                continue
            od = obj_data(o)
            if vsd and not renderer.has(o):
                renderer.add_model(ds.model(o))
            Re = np.stack([e.R for _, e in sel])
            te = np.stack([e.t for _, e in sel])
            errs = [dict() for _ in sel]
            for g in gts:
                if g.obj_id != o:
                    continue
                rd = _DepthRenderer(renderer, o, cam.K, W, H, od["radius"]) if vsd else None
                pes = calc_pose_errors_batch(
                    Re, te, g.R, g.t, pts=od["pts"], Rs=od["Rs"], ts=od["ts"], K=cam.K, diameter=od["diameter"],
                    depth_test=depth, render_depth=rd, delta=VSD_DELTA_MM, taus=VSD_TAUS, support_pts=od["support"])
                for i, pe in enumerate(pes):
                    errs[i][g.gt_id] = pe
                    if return_details:
                        est_id, e = sel[i]
                        details.append(dict(scene_id=sc, im_id=im, obj_id=o, est_id=est_id, gt_id=g.gt_id, score=e.score,
                                            mssd=pe.mssd, mspd=pe.mspd, vsd=list(pe.vsd) if pe.vsd is not None else None))
            for (est_id, e), er in zip(sel, errs):
                est_records.append(bop19.EstimateRecord(sc, im, o, est_id, e.score, er))
    scores = bop19.compute_scores(targets, gt_records, est_records, {o: i.diameter for o, i in info.items()},
                                  im_width=widths, n_top=n_top, visib_gt_min=visib_gt_min)
    scores["bop19_average_time_per_image"] = average_time_per_image(ests)
    scores["num_images"] = len(images)
    scores["unknown_estimates"] = unknown
    if return_details:
        scores["details"] = details
    return scores


def print_scores(scores: dict, console=None) -> None:
    """Print the AR table (overall and per object)."""
    from rich.console import Console
    from rich.table import Table

    c = console or Console()
    tab = Table(title=f"BOP 2019 scores ({scores['num_targets']} targets, {scores['num_estimates']} estimates evaluated)")
    for col in ("object", "targets", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
        tab.add_column(col, justify="right")
    for o, s in sorted(scores["per_object"].items(), key=lambda kv: int(kv[0])):
        tab.add_row(o, str(s["num_targets"]), f"{s['AR']:.4f}", f"{s['AR_VSD']:.4f}", f"{s['AR_MSSD']:.4f}", f"{s['AR_MSPD']:.4f}")
    tab.add_row("all", str(scores["num_targets"]), f"[bold]{scores['bop19_average_recall']:.4f}[/]",
                f"{scores['bop19_average_recall_vsd']:.4f}", f"{scores['bop19_average_recall_mssd']:.4f}",
                f"{scores['bop19_average_recall_mspd']:.4f}")
    c.print(tab)
    if scores.get("unknown_estimates"):
        c.print(f"{scores['unknown_estimates']} estimates are for images/objects that are not targets (ignored, as in BOP)")
