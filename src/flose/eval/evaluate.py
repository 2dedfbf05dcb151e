"""Dataset-level BOP 2019 evaluation: results CSV + BOP dataset -> scores (the ``flose evaluate`` command).

Glue only: reading files, rendering for VSD, and calling the pure functions of
:mod:`flose.eval.metrics` and :mod:`flose.eval.bop19`, whose docstrings state the toolkit semantics.

Choices that make the numbers equal the official toolkit's:
* models from ``models_eval/`` when the dataset has it (BOP evaluates on those), all vertices;
* test depth as ``float32(png) * depth_scale``; image width from the depth image (MSPD scaling);
* VSD renders sample the ray through ``(x + 0.5, y + 0.5)`` for pixel (x, y), as the toolkit's
  OpenGL renderer does (``pixel_offset=0.5``), rendered only inside a window around the projected model box
  (:func:`flose.eval.vsd.render_window`);
* per image and object, every estimate and every GT instance is rendered once (one ray cast for all of them) and
  reused against every GT / estimate; the test distance map is computed once per image (:mod:`flose.eval.vsd`);
* ``workers > 1`` spreads the images over spawned processes and merges their records in image order.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from flose.conventions import VSD_DELTA_MM, VSD_TAUS
from flose.io.bop import BopDataset
from flose.io.results import read_results_csv
from flose.io.files import read_depth
from flose.types import Estimate
from flose.eval import bop19, metrics, metrics_batch
from flose.eval import vsd as vsd_mod
from flose.eval.pose_errors import PoseErrors, calc_pose_errors_batch
from flose.errors import FloseInputError
from flose.geometry.render import Renderer
from flose.geometry.symmetry import symmetry_transformations

#: The toolkit's renderer samples pixel (x, y) at (x + 0.5, y + 0.5) in K's coordinates.
BOP_RENDER_PIXEL_OFFSET = 0.5


class _ImageEvaluator:
    """Raw errors of the selected estimates of one image at a time (what a ``--workers`` process runs).

    Holds the dataset reader, the renderer and the per-object data (vertices, symmetries, MSSD support points,
    bounding radius), all built on first use. ``__call__((sc, im, {obj_id: [(est_id, Estimate)]}))`` returns
    ``(image width px, gt_records, est_records, details)`` of that image; the values do not depend on which process
    computes them.
    """

    def __init__(self, root: Path, split: str, vsd: bool, return_details: bool, ray_threads: int = 0):
        self.ds = _dataset(root)
        self.split, self.vsd, self.return_details = split, vsd, return_details
        self.renderer = Renderer([]) if vsd else None
        if self.renderer is not None:
            self.renderer.ray_threads = ray_threads
        self.objs: dict[int, dict] = {}

    def obj_data(self, o: int) -> dict:
        if o not in self.objs:
            m = self.ds.model(o)
            Rs, ts = symmetry_transformations(self.ds.models_info[o].symmetries)
            pts = m.vertices
            self.objs[o] = dict(pts=pts, Rs=Rs, ts=ts, support=metrics_batch.mssd_support_points(pts),
                                radius=float(np.linalg.norm(pts, axis=1).max()),
                                diameter=self.ds.models_info[o].diameter)
            if self.vsd and not self.renderer.has(o):
                self.renderer.add_model(m)
        return self.objs[o]

    def _renders(self, o: int, od: dict, Rs, ts, K, W: int, H: int) -> list:
        """Depth renders ``(crop, (x0, y0))`` (None: outside the image) of object o in poses Rs (N, 3, 3), ts (N, 3)."""
        wins = vsd_mod.render_windows(K, Rs, ts, od["support"], od["radius"], W, H) if len(Rs) else []
        idx = [i for i, w in enumerate(wins) if w is not None]
        depths = self.renderer.render_depth_batch(o, [Rs[i] for i in idx], [ts[i] for i in idx], K,
                                                  [wins[i] for i in idx], pixel_offset=BOP_RENDER_PIXEL_OFFSET)
        out = [None] * len(wins)
        for i, d in zip(idx, depths):
            out[i] = (d, (wins[i][0], wins[i][1]))
        return out

    def __call__(self, task):
        sc, im, sel_by_obj = task
        ds, split = self.ds, self.split
        gts = ds.scene_gt(split, sc)[im]
        cam = ds.scene_cameras(split, sc)[im]
        K = cam.K
        W, H = cam.width, cam.height
        if self.vsd:
            depth = read_depth(ds.find_image(ds.scene_dir(split, sc), "depth", im), cam.depth_scale)
            H, W = depth.shape
        gt_records = [bop19.GTRecord(sc, im, g.gt_id, g.obj_id, float(g.visib_fract if g.visib_fract is not None else 1.0))
                      for g in gts]
        est_records, details = [], []
        for o, sel in sel_by_obj.items():
            od = self.obj_data(o)
            Re = np.stack([e.R for _, e in sel])
            te = np.stack([e.t for _, e in sel])
            gts_o = [g for g in gts if g.obj_id == o]
            errs = [dict() for _ in sel]
            dist_test = None
            if self.vsd and gts_o:
                # VSD shortcut per (estimate, GT); each estimate and each GT rendered once, in one ray cast each
                need = np.array([[metrics.sphere_projections_overlap(0.5 * od["diameter"], t, g.t) for g in gts_o]
                                 for t in te], dtype=bool).reshape(len(sel), len(gts_o))
                ei, gi = np.nonzero(need.any(axis=1))[0], np.nonzero(need.any(axis=0))[0]
                r_est = dict(zip(ei, self._renders(o, od, Re[ei], te[ei], K, W, H)))
                r_gt = dict(zip(gi, self._renders(o, od, np.array([gts_o[j].R for j in gi]).reshape(-1, 3, 3),
                                                  np.array([gts_o[j].t for j in gi]).reshape(-1, 3), K, W, H)))
                wins = [r[1] + (r[1][0] + r[0].shape[1], r[1][1] + r[0].shape[0])
                        for r in list(r_est.values()) + list(r_gt.values()) if r is not None]
                if len(gi) and wins:  # the test distances on the union of the render windows
                    dist_test = vsd_mod.test_dist(depth, K, (min(w[0] for w in wins), min(w[1] for w in wins),
                                                             max(w[2] for w in wins), max(w[3] for w in wins)))
            for j, g in enumerate(gts_o):
                pes = calc_pose_errors_batch(Re, te, g.R, g.t, pts=od["pts"], Rs=od["Rs"], ts=od["ts"], K=K,
                                             diameter=od["diameter"], support_pts=od["support"])
                if self.vsd:
                    vs = np.ones((len(sel), len(VSD_TAUS)))
                    rows = np.nonzero(need[:, j])[0]
                    if len(rows) and dist_test is not None:
                        st = vsd_mod.gt_state(r_gt[j], dist_test, K, VSD_DELTA_MM)
                        vs[rows] = vsd_mod.vsd_against_gt(st, [r_est[b] for b in rows], dist_test, K, VSD_DELTA_MM,
                                                          VSD_TAUS, od["diameter"])
                    pes = [PoseErrors(pe.mssd, pe.mspd, tuple(float(x) for x in v)) for pe, v in zip(pes, vs)]
                for i, pe in enumerate(pes):
                    errs[i][g.gt_id] = pe
                    if self.return_details:
                        est_id, e = sel[i]
                        details.append(dict(scene_id=sc, im_id=im, obj_id=o, est_id=est_id, gt_id=g.gt_id, score=e.score,
                                            mssd=pe.mssd, mspd=pe.mspd, vsd=list(pe.vsd) if pe.vsd is not None else None))
            for (est_id, e), er in zip(sel, errs):
                est_records.append(bop19.EstimateRecord(sc, im, o, est_id, e.score, er))
        return W, gt_records, est_records, details


def _dataset(root: Path) -> BopDataset:
    return BopDataset(root, models_dir="models_eval" if (root / "models_eval" / "models_info.json").is_file() else None)


_WORKER: dict = {}


def _worker_init(root, split, vsd, return_details) -> None:
    """Start of a ``--workers`` process: one thread for torch (if loaded) and for the ray caster."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    _WORKER["ev"] = _ImageEvaluator(Path(root), split, vsd, return_details, ray_threads=1)


def _worker_run(task):
    return _WORKER["ev"](task)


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
    workers: int = 1,
) -> dict:
    """Score estimates (a results CSV path or a list of :class:`Estimate`) on ``dataset/split``.

    Returns the :func:`flose.eval.bop19.compute_scores` dict plus ``bop19_average_time_per_image``,
    ``num_images``, ``unknown_estimates`` (rows whose image/object is not a target: ignored, as
    BOP does) and, with ``return_details``, ``details``: per evaluated estimate and GT of the same
    object, the raw errors ``{scene_id, im_id, obj_id, est_id, gt_id, score, mssd, mspd, vsd}``.
    ``images``: a set of ``(scene_id, im_id)`` to score on (targets of other images are dropped, so a run on
    part of a split is not counted as missing the rest; not the BOP protocol, for benchmarks on subsets).
    ``workers``: processes (spawned) that compute the errors of different images; the records are merged in image
    order, so the scores are the same, bit for bit, for any count (>= 1; 1 = in this process).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    root = Path(dataset)
    ds = _dataset(root)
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

    images = sorted(tgt_objs)
    widths, tasks = {}, []
    for sc, im in images:  # input checks here, before any work (and any worker) starts
        if ds.scene_gt(split, sc).get(im) is None:
            raise FloseInputError(ds.scene_dir(split, sc) / "scene_gt.json", f"target image {im} has no GT", "check the targets file")
        ds.scene_cameras(split, sc)[im]  # the camera exists (KeyError here, as before, not in a worker)
        if vsd:
            p = ds.find_image(ds.scene_dir(split, sc), "depth", im)
            if p is None:
                raise FloseInputError(ds.scene_dir(split, sc) / "depth" / f"{im:06d}.png", "depth image not found",
                                      "VSD needs the test depth (or evaluate with vsd=False)")
        tasks.append((sc, im, {o: selected[(sc, im, o)] for o in tgt_objs[(sc, im)] if selected[(sc, im, o)]}))

    if workers == 1 or len(tasks) < 2:
        pool, outs = None, map(_ImageEvaluator(root, split, vsd, return_details), tasks)
    else:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=mp.get_context("spawn"),
                                   initializer=_worker_init, initargs=(str(root), split, vsd, return_details))
        # contiguous chunks of images per task batch; map() yields in task order, so the merge is deterministic
        outs = pool.map(_worker_run, tasks, chunksize=max(1, min(16, len(tasks) // (4 * workers))))
    if progress:
        from tqdm import tqdm

        outs = tqdm(outs, total=len(tasks), desc="evaluating", unit="img")
    gt_records, est_records, details = [], [], []
    try:
        for (sc, _im, _), (W, g_rec, e_rec, det) in zip(tasks, outs):
            widths[sc] = W  # the image width for MSPD, from the depth image when VSD reads it
            gt_records += g_rec
            est_records += e_rec
            details += det
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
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
