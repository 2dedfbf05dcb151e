"""BOP 2019 scoring: matching of estimates to GT, recalls, AR_VSD / AR_MSSD / AR_MSPD / AR.

Pure aggregation over plain records (no file I/O); the errors themselves come from :mod:`flose.eval.pose_errors`.
The semantics are those of the BOP toolkit
(``scripts/eval_bop19_pose.py`` -> ``eval_calc_errors.py`` -> ``eval_calc_scores.py`` ->
``pose_matching.match_poses_scene`` -> ``score.calc_localization_scores``), localisation mode:

Estimate selection (``eval_calc_errors.py``)
    Only estimates of a (scene, image, object) listed in the targets are evaluated. Per target
    they are sorted by score, descending, stably (ties keep the results-file order), and the first
    ``n_top`` are kept: ``n_top = -1`` (BOP 2019) keeps ``inst_count`` of the target,
    ``0`` keeps all, ``n > 0`` keeps n. Errors are computed against every GT of the same object
    in the image.
GT validity (``eval_calc_scores.py``)
    Only images listed in the targets take part. With ``visib_gt_min < 0`` (BOP 2019: -1) the GTs
    of an image are sorted by ``visib_fract`` descending (stable: ties by gt_id) and, for each
    target object, the first ``inst_count`` of that object are valid; all other GTs (other
    objects, surplus instances) are invalid. With ``visib_gt_min >= 0`` a GT is valid if its object
    is a target of the image and ``visib_fract >= visib_gt_min``.
Matching (``pose_matching.match_poses``), separately for every error type and every threshold
    (and every tau for VSD): per image and object, estimates in descending score order (stable);
    each one takes, among the valid GTs not matched yet, the one with the smallest error that
    is strictly below the threshold (ties: the lowest gt_id). An estimate with no such GT is
    unmatched. A match is a true positive.
Recall (``score.calc_localization_scores``)
    ``recall = true positives / targets``, pooled over all images and objects; targets = valid
    GTs (with ``n_top > 0``: ``min(n_top, valid GTs)`` per image and object). Per-object recall
    likewise, 0.0 for an object with no target.
AR (``eval_bop19_pose.py``)
    AR_VSD = mean of the 10 x 10 recalls (tau outer, threshold inner), AR_MSSD and AR_MSPD the
    mean of their 10 recalls, AR = mean of the three.

Error normalisation before thresholding (``eval_calc_scores.py``): MSSD / diameter,
``(640 / image width) * MSPD``; VSD is already normalised by the diameter.

Shortcuts of ``eval_calc_errors.py`` (reproduced by :func:`calc_pose_errors`): MSSD = +inf
if ``||t_est - t_gt|| >= diameter``; VSD = 1 for every tau if the projections of the bounding
spheres do not overlap; MSPD is always computed.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from flose.conventions import (
    MSPD_CORRECT_TH,
    MSPD_REFERENCE_WIDTH,
    MSSD_CORRECT_TH,
    VSD_CORRECT_TH,
    VSD_TAUS,
)
from flose.types import Target
from flose.eval.pose_errors import PoseErrors

__all__ = [
    "GTRecord",
    "PoseErrors",
    "EstimateRecord",
    "select_top_estimates",
    "valid_gts",
    "match_estimates",
    "localization_recall",
    "compute_scores",
]


# ----------------------------------------------------------------------------------------------
# Records
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GTRecord:
    """One GT instance of an image (one entry of ``scene_gt.json`` + ``scene_gt_info.json``).

    gt_id: index of the instance in the image's ``scene_gt`` list. visib_fract: BOP visible
    fraction (``scene_gt_info.json``), used to pick the valid GTs.
    """

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    visib_fract: float


@dataclass(frozen=True)
class EstimateRecord:
    """One evaluated estimate with its errors against the GTs of the same object in its image.

    est_id: index of the estimate among the estimates of the same (scene, im, obj) in results
        file order (breaks score ties like the toolkit's stable sort).
    errors: gt_id -> :class:`PoseErrors`. Errors w.r.t. invalid GTs may be left out (they are
        never matched).
    """

    scene_id: int
    im_id: int
    obj_id: int
    est_id: int
    score: float
    errors: Mapping[int, PoseErrors] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# Selection and validity
# ----------------------------------------------------------------------------------------------
def _targets_org(targets: Iterable[Target]) -> dict:
    """{(scene_id, im_id): {obj_id: inst_count}} (a later duplicate overrides, as in the toolkit)."""
    org: dict = {}
    for t in targets:
        org.setdefault((int(t.scene_id), int(t.im_id)), {})[int(t.obj_id)] = int(t.inst_count)
    return org


def _n_top_curr(n_top: int, inst_count: int) -> int | None:
    if n_top == 0:
        return None
    if n_top == -1:
        return inst_count
    if n_top > 0:
        return n_top
    raise ValueError(f"n_top must be -1, 0 or positive, got {n_top}")


def select_top_estimates(targets: Iterable[Target], estimates: Sequence, n_top: int = -1) -> list[tuple[int, object]]:
    """The estimates BOP evaluates (``eval_calc_errors.py``), as ``(est_id, estimate)`` pairs.

    estimates: any objects with ``scene_id, im_id, obj_id, score`` (e.g. :class:`flose.types.
    Estimate`), in results-file order. est_id = the estimate's index among those of the same
    (scene, im, obj) in that order. Estimates of a (scene, im, obj) that is not a target are
    dropped; per target the ``n_top`` best (see module doc; -1 = inst_count) by score are kept,
    ties in file order. Output order: by target, then descending score.
    """
    org = _targets_org(targets)
    groups: dict = defaultdict(list)
    for est in estimates:
        key = (int(est.scene_id), int(est.im_id), int(est.obj_id))
        groups[key].append(est)
    out = []
    for (scene_id, im_id), objs in org.items():
        for obj_id, inst_count in objs.items():
            ests = groups.get((scene_id, im_id, obj_id), [])
            ranked = sorted(enumerate(ests), key=lambda x: x[1].score, reverse=True)
            out.extend(ranked[slice(0, _n_top_curr(n_top, inst_count))])
    return out


def valid_gts(targets: Iterable[Target], gts: Iterable[GTRecord], visib_gt_min: float = -1.0) -> dict:
    """{(scene_id, im_id, gt_id): valid} for every GT of a target image (see module doc)."""
    org = _targets_org(targets)
    by_im: dict = defaultdict(list)
    for g in gts:
        by_im[(int(g.scene_id), int(g.im_id))].append(g)
    valid = {}
    for key, objs in org.items():
        im_gts = sorted(by_im.get(key, []), key=lambda g: g.gt_id)
        if visib_gt_min >= 0:
            for g in im_gts:
                valid[key + (g.gt_id,)] = g.obj_id in objs and g.visib_fract >= visib_gt_min
        else:
            to_add = dict(objs)
            for g in sorted(im_gts, key=lambda g: g.visib_fract, reverse=True):
                if to_add.get(g.obj_id, 0) > 0:
                    valid[key + (g.gt_id,)] = True
                    to_add[g.obj_id] -= 1
                else:
                    valid[key + (g.gt_id,)] = False
    return valid


# ----------------------------------------------------------------------------------------------
# Matching and recall
# ----------------------------------------------------------------------------------------------
def _group_for_matching(estimates: Sequence[EstimateRecord]) -> list:
    """[(scene_id, im_id, [(est, sorted gt_ids), ...] in matching order)] per image and object."""
    by_im_obj: dict = defaultdict(list)
    for e in estimates:
        by_im_obj[(e.scene_id, e.im_id, e.obj_id)].append(e)
    groups = []
    for (scene_id, im_id, _obj), ests in by_im_obj.items():
        ests = sorted(ests, key=lambda e: e.est_id)
        ests = sorted(ests, key=lambda e: e.score, reverse=True)  # stable: ties keep est_id order
        groups.append((scene_id, im_id, [(e, sorted(e.errors)) for e in ests]))
    return groups


def _match_groups(groups: list, valid: Mapping, error_fn: Callable, threshold: float) -> dict:
    matched: dict = {}
    for scene_id, im_id, ests in groups:
        for e, gt_ids in ests:
            best_gt = -1
            best_err = threshold
            for gt_id in gt_ids:
                key = (scene_id, im_id, gt_id)
                if not valid.get(key, False) or key in matched:
                    continue
                err = error_fn(e, e.errors[gt_id])
                if err is not None and err < best_err:
                    best_gt, best_err = gt_id, err
            if best_gt >= 0:
                matched[(scene_id, im_id, best_gt)] = e.est_id
    return matched


def match_estimates(
    estimates: Sequence[EstimateRecord],
    valid: Mapping,
    error_fn: Callable[[EstimateRecord, PoseErrors], float | None],
    threshold: float,
) -> dict:
    """Greedy BOP matching for one error type and one threshold.

    estimates: the evaluated estimates (already selected). valid: output of :func:`valid_gts`.
    error_fn(est, errors) -> the normalised error to compare with ``threshold`` (None = no
    error, never matches). Per image and object, estimates go in descending score order (ties:
    lower est_id first); each takes the valid, still unmatched GT with the smallest error
    strictly below ``threshold`` (ties: lower gt_id). Returns {(scene_id, im_id, gt_id): est_id}
    of the matched (= correct) GTs.
    """
    return _match_groups(_group_for_matching(estimates), valid, error_fn, threshold)


def _target_counts(valid: Mapping, gt_obj: Mapping, n_top: int):
    """Targets per object (dict) from the valid GTs."""
    per_im_obj: dict = defaultdict(int)
    for key, ok in valid.items():
        if ok:
            per_im_obj[(key[0], key[1], gt_obj[key])] += 1
    obj_tars: dict = defaultdict(int)
    for (_s, _i, obj_id), n in per_im_obj.items():
        obj_tars[obj_id] += min(n_top, n) if n_top > 0 else n
    return obj_tars


def localization_recall(matched: Mapping, valid: Mapping, gt_obj: Mapping, n_top: int = -1):
    """(recall, {obj_id: recall}, {obj_id: num_targets}) as ``score.calc_localization_scores``.

    gt_obj: {(scene_id, im_id, gt_id): obj_id}.
    """
    return _recall(matched, valid, gt_obj, _target_counts(valid, gt_obj, n_top))


def _recall(matched: Mapping, valid: Mapping, gt_obj: Mapping, obj_tars: Mapping):
    """:func:`localization_recall` with the targets per object (:func:`_target_counts`) given."""
    obj_tps: dict = defaultdict(int)
    for key in matched:
        if valid.get(key, False):
            obj_tps[gt_obj[key]] += 1
    tars = sum(obj_tars.values())
    tps = sum(obj_tps.values())
    recall = 0.0 if tars == 0 else tps / float(tars)
    obj_recalls = {o: (0.0 if n == 0 else obj_tps[o] / float(n)) for o, n in obj_tars.items()}
    return recall, obj_recalls, dict(obj_tars)


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------
def compute_scores(
    targets: Sequence[Target],
    gts: Sequence[GTRecord],
    estimates: Sequence[EstimateRecord],
    diameters: Mapping[int, float],
    im_width: int | Mapping[int, int] = MSPD_REFERENCE_WIDTH,
    *,
    n_top: int = -1,
    visib_gt_min: float = -1.0,
    vsd_taus: Sequence[float] = VSD_TAUS,
    vsd_correct_th: Sequence[float] = VSD_CORRECT_TH,
    mssd_correct_th: Sequence[float] = MSSD_CORRECT_TH,
    mspd_correct_th: Sequence[float] = MSPD_CORRECT_TH,
    obj_ids: Iterable[int] | None = None,
) -> dict:
    """BOP 2019 scores of one dataset split.

    targets: the ``test_targets_bop19.json`` entries. gts: every GT instance of the target images
        (:class:`GTRecord`). estimates: :class:`EstimateRecord` with *raw* errors; the n_top
        selection is re-applied here (so passing all estimates or only the selected ones gives
        the same result). diameters: {obj_id: mm}. im_width: image width in px (one int, or
        {scene_id: width}) for the MSPD scaling ``640 / width``.
    obj_ids: objects to report in ``per_object`` (default: the target objects); an object with no
        target gets recall 0.

    Returns a dict: ``bop19_average_recall`` (AR), ``bop19_average_recall_vsd``, ``_mssd``,
    ``_mspd``, ``recall_vsd`` (len(taus) x len(vsd_correct_th) nested list, tau outer),
    ``recall_mssd``, ``recall_mspd`` (lists), ``num_targets``, ``num_estimates`` (evaluated
    estimates), ``per_object`` ({str(obj_id): {AR, AR_VSD, AR_MSSD, AR_MSPD, num_targets}}).
    """
    targets = list(targets)
    org = _targets_org(targets)
    valid = valid_gts(targets, gts, visib_gt_min)
    gt_obj = {(int(g.scene_id), int(g.im_id), int(g.gt_id)): int(g.obj_id) for g in gts}

    # Re-apply the estimate selection on the records (ties by est_id = file order).
    ordered = sorted(estimates, key=lambda e: (e.scene_id, e.im_id, e.obj_id, e.est_id))
    selected: list[EstimateRecord] = []
    for _, rec in select_top_estimates(targets, ordered, n_top):
        selected.append(rec)

    def width_of(scene_id: int) -> float:
        if isinstance(im_width, Mapping):
            return float(im_width[scene_id])
        return float(im_width)

    diam = {int(k): float(v) for k, v in diameters.items()}

    def err_mssd(est, pe):
        return None if pe.mssd is None else pe.mssd / diam[est.obj_id]

    def err_mspd(est, pe):
        if pe.mspd is None:
            return None
        return (float(MSPD_REFERENCE_WIDTH) / width_of(est.scene_id)) * pe.mspd

    def err_vsd(i):
        return lambda est, pe: None if pe.vsd is None else pe.vsd[i]

    obj_n = _target_counts(valid, gt_obj, n_top)
    groups = _group_for_matching(selected)

    def run(error_fn, ths):
        recs, objs = [], []
        for th in ths:
            matched = _match_groups(groups, valid, error_fn, float(th))
            r, obj_r, _ = _recall(matched, valid, gt_obj, obj_n)  # the target counts once, not per threshold
            recs.append(r)
            objs.append(obj_r)
        return recs, objs

    vsd_rec, vsd_obj = [], []
    for i in range(len(vsd_taus)):
        r, o = run(err_vsd(i), vsd_correct_th)
        vsd_rec.append(r)
        vsd_obj.extend(o)
    mssd_rec, mssd_obj = run(err_mssd, mssd_correct_th)
    mspd_rec, mspd_obj = run(err_mspd, mspd_correct_th)

    ar_vsd = float(np.mean([x for row in vsd_rec for x in row]))
    ar_mssd = float(np.mean(mssd_rec))
    ar_mspd = float(np.mean(mspd_rec))
    ar = float(np.mean([ar_vsd, ar_mssd, ar_mspd]))

    if obj_ids is None:
        report_ids = sorted({o for objs in org.values() for o in objs})
    else:
        report_ids = sorted(int(o) for o in obj_ids)
    per_object = {}
    for o in report_ids:
        a_vsd = float(np.mean([d.get(o, 0.0) for d in vsd_obj]))
        a_mssd = float(np.mean([d.get(o, 0.0) for d in mssd_obj]))
        a_mspd = float(np.mean([d.get(o, 0.0) for d in mspd_obj]))
        per_object[str(o)] = {
            "AR": float(np.mean([a_vsd, a_mssd, a_mspd])),
            "AR_VSD": a_vsd,
            "AR_MSSD": a_mssd,
            "AR_MSPD": a_mspd,
            "num_targets": int(obj_n.get(o, 0)),
        }

    return {
        "bop19_average_recall": ar,
        "bop19_average_recall_vsd": ar_vsd,
        "bop19_average_recall_mssd": ar_mssd,
        "bop19_average_recall_mspd": ar_mspd,
        "recall_vsd": [[float(x) for x in row] for row in vsd_rec],
        "recall_mssd": [float(x) for x in mssd_rec],
        "recall_mspd": [float(x) for x in mspd_rec],
        "num_targets": int(sum(obj_n.values())),
        "num_estimates": len(selected),
        "per_object": per_object,
    }
