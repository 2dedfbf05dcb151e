"""A BOP split through :class:`~flose.inference.estimator.PoseEstimator` -> a BOP results CSV (``flose predict
--dataset DIR --split test --out FILE.csv``).

Targets from ``test_targets_bop19.json`` (or every GT instance when the file is absent). Masks from the GT
``mask_visib`` (``masks="gt"``, one estimate per annotated instance) or from a BOP detections JSON
(``detections=FILE``: the ``2 x inst_count`` best-scored detections per target). One image at a time; every finished
image is appended to a journal (``FILE.csv.partial.jsonl``, :class:`ResultsJournal`) so an interrupted run resumes
where it stopped with the same settings; the CSV itself is written atomically at the end, with one time per image.

Sharded runs (``--shard I/N``, or automatically under torchrun): shard ``I`` estimates the images whose index in
the sorted image list is ``I`` modulo ``N`` and writes ``FILE.shard-I-of-N.csv`` with its own summary;
``flose merge-results`` (:func:`merge_results`) checks the shards' settings and joins them into one CSV.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from flose.errors import FloseInputError
from flose.geometry.render import Renderer
from flose.inference.estimator import PoseEstimator
from flose.inference.types import PoseRequest, StageTimes
from flose.io.bop import BopDataset
from flose.io.results import read_detections, read_results_csv, write_results_csv
from flose.io.files import atomic_write_bytes, check_writable, read_json, write_json, write_png
from flose.types import Estimate
from flose.viz import overlay_poses


def image_requests(ds: BopDataset, split: str, sc: int, im: int, targets: list, masks: str, dets: dict | None):
    """The frame of image (sc, im) and one :class:`PoseRequest` per estimated instance of its targets (keys
    ``(scene_id, im_id, obj_id, gt_id or "detK")``). Instances with an empty visible mask are returned in ``empty``
    (their keys), not as requests."""
    info = ds.models_info
    fr = ds.frame(split, sc, im, rgb=True, depth=True, masks="mask_visib" if masks == "gt" else None)
    reqs, empty = [], []
    for tg in targets:
        if tg.obj_id not in info:
            raise FloseInputError(ds.root / "models" / "models_info.json", f"object {tg.obj_id} of the targets is not in models_info",
                                  "use the dataset's own targets file")
        model = ds.model(tg.obj_id)
        if dets is None:
            for g in fr.gts:
                if g.obj_id != tg.obj_id:
                    continue
                m = fr.masks_visib.get(g.gt_id)
                if m is None or not m.any():
                    empty.append((sc, im, tg.obj_id, g.gt_id))
                    continue
                reqs.append(PoseRequest(depth=fr.depth, camera=fr.camera, model=model, diameter=info[tg.obj_id].diameter,
                                        rgb=fr.rgb, mask=m, key=(sc, im, tg.obj_id, g.gt_id)))
        else:
            cand = sorted((d for d in dets.get((sc, im), []) if d.obj_id == tg.obj_id), key=lambda d: -d.score)
            for k, d in enumerate(cand[: 2 * tg.inst_count]):
                reqs.append(PoseRequest(depth=fr.depth, camera=fr.camera, model=model, diameter=info[tg.obj_id].diameter,
                                        rgb=fr.rgb, mask=d.mask, box=None if d.mask is not None else tuple(d.bbox),
                                        score=float(d.score), key=(sc, im, tg.obj_id, f"det{k}")))
    return fr, reqs, empty


def check_coverage(est: PoseEstimator, ds: BopDataset, obj_ids) -> list[int]:
    """Object ids of ``ds`` whose meshes the checkpoint was not trained on."""
    return [o for o in sorted(set(obj_ids)) if not est.covers(ds.model(o))]


def _file_digest(path: Path | None) -> str | None:
    if path is None or not Path(path).is_file():
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


class ResultsJournal:
    """The append-only record of a dataset run (``FILE.csv.partial.jsonl``): a header line that fingerprints what
    the results depend on, then one JSON line per finished image. A rerun resumes only when the header matches;
    a line cut by an interruption is dropped (that image is redone)."""

    def __init__(self, path: Path, fingerprint: dict):
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.header = {"flose_journal": 1, "fingerprint": fingerprint}

    def open(self, resume: bool) -> dict[tuple[int, int], dict]:
        """Start or resume; returns the finished images' records by (scene_id, im_id)."""
        done: dict[tuple[int, int], dict] = {}
        if resume and self.path.is_file():
            lines = self.path.read_text().splitlines()
            try:
                head = json.loads(lines[0]) if lines else None
            except json.JSONDecodeError:
                head = None
            if head != self.header:
                theirs = (head or {}).get("fingerprint", {}) if isinstance(head, dict) else {}
                diff = sorted(k for k in set(theirs) | set(self.fingerprint) if theirs.get(k) != self.fingerprint.get(k))
                raise FloseInputError(self.path, "partial results of an earlier run were made with other settings "
                                      f"({', '.join(diff) or 'an older format'} differ)",
                                      "rerun with the same settings to resume, or pass --no-resume to start over")
            good = [lines[0]]
            for line in lines[1:]:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue
                done[(rec["scene_id"], rec["im_id"])] = rec
                good.append(line)
            atomic_write_bytes(self.path, "".join(x + "\n" for x in good).encode())
        else:
            atomic_write_bytes(self.path, (json.dumps(self.header) + "\n").encode())
        return done

    def append(self, fh, rec: dict) -> None:
        fh.write(json.dumps(rec) + "\n")
        fh.flush()

    def records(self) -> dict[tuple[int, int], dict]:
        out = {}
        for line in self.path.read_text().splitlines()[1:]:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            out[(rec["scene_id"], rec["im_id"])] = rec
        return out


def parse_shard(spec: str) -> tuple[int, int]:
    """``"I/N"`` -> ``(I, N)`` with ``0 <= I < N``; anything else is a one-line :class:`FloseInputError`."""
    m = re.fullmatch(r"\s*(-?\d+)\s*/\s*(-?\d+)\s*", str(spec))
    if m is None:
        raise FloseInputError(None, f"--shard {spec!r} is not I/N", "pass e.g. --shard 0/4 (shard I of N, I in 0..N-1)",
                              field="--shard")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1:
        raise FloseInputError(None, f"--shard {spec}: N = {n} is below 1", "pass N >= 1 shards", field="--shard")
    if not 0 <= i < n:
        raise FloseInputError(None, f"--shard {spec}: index {i} is not in 0..{n - 1}", f"pass I in 0..{n - 1}",
                              field="--shard")
    return i, n


def shard_from_env() -> tuple[int, int] | None:
    """``(RANK, WORLD_SIZE)`` under torchrun with more than one process, else None."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return (int(os.environ.get("RANK", "0")), world) if world > 1 else None


def shard_csv_path(out_csv: str | Path, shard: tuple[int, int]) -> Path:
    """``OUT.csv`` -> ``OUT.shard-I-of-N.csv``: the CSV shard ``I`` of ``N`` writes."""
    p = Path(out_csv)
    return p.with_name(f"{p.stem}.shard-{shard[0]}-of-{shard[1]}{p.suffix or '.csv'}")


def predict_dataset(est: PoseEstimator, dataset: str | Path, split: str, out_csv: str | Path, *,
                    masks: str = "gt", detections: str | Path | None = None,
                    targets_filename: str = "test_targets_bop19.json", resume: bool = True, progress: bool = True,
                    max_images: int | None = None, overlays_dir: str | Path | None = None, strict: bool = False,
                    shard: tuple[int, int] | None = None) -> dict:
    """Estimate every target of a BOP split; write the results CSV, ``FILE.csv.summary.json`` (counts, stage times and
    the inference settings) and, when images or instances were skipped, ``FILE.csv.skipped.jsonl``.

    shard: ``(I, N)``: only the images whose index in the sorted image list (after ``max_images``) is ``I`` modulo
    ``N``; the summary then records the shard and its images (for :func:`merge_results`).

    One bad image (unreadable depth or RGB, missing mask, bad camera) or instance is skipped and recorded, unless
    ``strict``. A failed pose gives no CSV row (BOP counts it as a miss); low-confidence poses are written and counted.
    """
    ds = BopDataset(dataset)
    out_csv = check_writable(out_csv, "results CSV")
    if masks not in ("gt", "detections"):
        raise FloseInputError(None, f"unknown mask source {masks!r}", "use gt (mask_visib) or detections (with --detections FILE)")
    if max_images is not None and max_images < 1:
        raise FloseInputError(None, f"--max-images {max_images} is not positive", "pass a positive count, or leave it out for all")
    dets = None
    if detections is not None:
        dets = read_detections(detections)
        masks = "detections"
    elif masks == "detections":
        raise FloseInputError(None, "--masks detections needs --detections FILE.json", "pass the BOP detections file")
    by_image = defaultdict(list)
    for tg in ds.targets(split, targets_filename, required=targets_filename != "test_targets_bop19.json"):
        by_image[(tg.scene_id, tg.im_id)].append(tg)
    images = sorted(by_image)
    if max_images:
        images = images[:max_images]
    if not images:
        raise FloseInputError(ds.root / split, "no target images to estimate", "check --split and the targets file")
    n_all = len(images)
    if shard is not None:
        i_sh, n_sh = int(shard[0]), int(shard[1])
        if n_sh < 1 or not 0 <= i_sh < n_sh:
            raise FloseInputError(None, f"shard {i_sh}/{n_sh} is out of range", "use I in 0..N-1 and N >= 1", field="shard")
        images = images[i_sh::n_sh]
    missing = check_coverage(est, ds, [tg.obj_id for k in images for tg in by_image[k]])
    if missing and not est.allow_unseen:
        raise FloseInputError(ds.root / "models", f"the checkpoint {est.run_dir} was not trained on objects {missing} of this dataset",
                              "train a model on this dataset (`flose train --dataset ...`) or pass --allow-unseen")
    # one-off per object (multi-view query features, cached on disk): done before the timed images, as BOP
    # onboarding; reported separately
    t_prep = time.perf_counter()
    for o in sorted({tg.obj_id for k in images for tg in by_image[k]}):
        est.prepare_object(ds.model(o), ds.models_info[o].diameter)
    t_prep = time.perf_counter() - t_prep
    fingerprint = {"dataset": str(ds.root.resolve()), "split": split, "targets": targets_filename,
                   "targets_file": _file_digest(ds.root / targets_filename), "masks": masks,
                   "detections": _file_digest(Path(detections)) if detections is not None else None,
                   "checkpoint": est.checkpoint_digest(), "config": est.config.to_dict(), "max_images": max_images,
                   "shard": list(shard) if shard is not None else None}
    journal = ResultsJournal(out_csv.with_name(out_csv.name + ".partial.jsonl"), fingerprint)
    skipped_path = out_csv.with_name(out_csv.name + ".skipped.jsonl")
    done = journal.open(resume)
    if not done and skipped_path.exists():
        skipped_path.unlink()
    todo = [k for k in images if k not in done]
    stage = StageTimes()
    it = todo
    if progress:
        from tqdm import tqdm  # only for the progress bar

        it = tqdm(todo, desc="predict", unit="img")
    renderer = None
    n_fail = n_low = 0
    skips: list[dict] = []
    with open(journal.path, "a") as fh:
        for sc, im in it:
            try:
                fr, reqs, empty = image_requests(ds, split, sc, im, by_image[(sc, im)], masks, dets)
            except FloseInputError as e:
                if strict:
                    raise
                skips.append({"scene_id": sc, "im_id": im, "reason": str(e)})
                journal.append(fh, {"scene_id": sc, "im_id": im, "time": 0.0, "rows": [], "skipped": str(e)})
                continue
            skips += [{"scene_id": k[0], "im_id": k[1], "obj_id": k[2], "gt_id": k[3], "reason": "empty visible mask"}
                      for k in empty]
            t0 = time.perf_counter()
            ests = est.estimate(reqs)
            dt = time.perf_counter() - t0
            rows = []
            for r, e in zip(reqs, ests):
                stage.add(e)
                if e.status == "failed":  # no pose: no row (BOP counts a missing estimate as a miss)
                    n_fail += 1
                    skips.append({"scene_id": sc, "im_id": im, "obj_id": int(r.model.obj_id), "key": str(r.key),
                                  "reason": f"no pose: {e.message}"})
                    continue
                n_low += e.status == "low_confidence"
                rows.append({"obj_id": int(r.model.obj_id), "score": e.score, "R": e.R.reshape(9).tolist(),
                             "t": e.t.tolist(), "status": e.status})
            journal.append(fh, {"scene_id": sc, "im_id": im, "time": dt, "rows": rows})
            if overlays_dir is not None:
                if renderer is None:
                    renderer = Renderer({o: ds.model(o) for o in ds.models_info})
                poses = [(int(r.model.obj_id), e.R, e.t, None, f"obj {int(r.model.obj_id)} {e.score:.2f}")
                         for r, e in zip(reqs, ests) if e.ok]
                write_png(Path(overlays_dir) / f"{sc:06d}_{im:06d}.png", overlay_poses(fr.rgb, fr.depth, fr.camera.K, poses, renderer))
    if skips:
        with open(skipped_path, "a") as fh:
            for s_ in skips:
                fh.write(json.dumps(s_) + "\n")
    # the final CSV: every image in order (resumed ones with their recorded times)
    recs = journal.records()
    estimates = []
    for key in images:
        rec = recs.get(key)
        if rec is None:
            continue
        for r in rec["rows"]:
            estimates.append(Estimate(key[0], key[1], int(r["obj_id"]), float(r["score"]), np.asarray(r["R"]).reshape(3, 3),
                                      np.asarray(r["t"]), float(rec["time"])))
    write_results_csv(out_csv, estimates)
    timed = [recs[k]["time"] for k in images if k in recs and "skipped" not in recs[k]]
    summary = {"images": len(images), "resumed_images": len(images) - len(todo), "estimates": len(estimates),
               "failed": n_fail, "low_confidence": n_low, "skipped_images": sum(1 for k in images if "skipped" in recs.get(k, {})),
               "skipped": len(skips), "skip_reasons": [s_["reason"] for s_ in skips[:5]],
               "mean_seconds_per_object": stage.mean(), "objects_timed": stage.n,
               "mean_seconds_per_image": float(np.mean(timed)) if timed else 0.0,
               "object_preparation_s": t_prep, "csv": str(out_csv), "inference_config": est.config.to_dict(),
               "checkpoint": str(est.run_dir), "settings": {k: v for k, v in fingerprint.items() if k not in ("config", "shard")},
               "shard": list(shard) if shard is not None else None, "images_total": n_all}
    if shard is not None:
        summary["image_keys"] = [list(k) for k in images]
    write_json(out_csv.with_name(out_csv.name + ".summary.json"), summary)
    journal.path.unlink()
    return summary


def _comparable(d: dict) -> dict:
    """A summary's settings without those that may differ between the shards of one run (each its own GPU)."""
    return {k: v for k, v in d.items() if k not in ("device", "threads")}


def merge_results(out_csv: str | Path, shard_csvs: list[str | Path]) -> dict:
    """Join the CSVs of the shards of one sharded run (:func:`predict_dataset` with ``shard``) into one BOP CSV.

    Each shard needs its ``SHARD.csv.summary.json``. Refused (one-line :class:`FloseInputError`): a missing or
    unsharded summary, shards of different ``N`` or a repeated or missing index, other inference settings, checkpoint,
    dataset, split, targets or masks, and an image in two shards. Rows are ordered by (scene_id, im_id) as a
    one-process run writes them. Writes ``FILE.csv.summary.json`` (the shards' counts added up) and, when a shard
    skipped items, ``FILE.csv.skipped.jsonl``. Returns the summary."""
    if not shard_csvs:
        raise FloseInputError(None, "no shard CSVs to merge", "pass the FILE.shard-I-of-N.csv files of every shard")
    out_csv = check_writable(out_csv, "merged results CSV")
    sums, paths = [], [Path(p) for p in shard_csvs]
    for p in paths:
        sp = p.with_name(p.name + ".summary.json")
        if not p.is_file():
            raise FloseInputError(p, "shard CSV not found", "pass the FILE.shard-I-of-N.csv files `flose predict --shard` wrote")
        if not sp.is_file():
            raise FloseInputError(sp, "the shard's summary is missing", "merge only CSVs written by `flose predict --shard I/N`")
        s = read_json(sp, "shard summary")
        if not isinstance(s, dict) or not s.get("shard") or "inference_config" not in s or "settings" not in s:
            raise FloseInputError(sp, "not the summary of a sharded run", "merge only CSVs written by `flose predict --shard I/N`")
        sums.append(s)
    ref, ref_p = sums[0], paths[0]
    n = int(ref["shard"][1])
    seen: dict[int, Path] = {}
    for p, s in zip(paths, sums):
        i, n_i = int(s["shard"][0]), int(s["shard"][1])
        if n_i != n:
            raise FloseInputError(p, f"shard {i} of {n_i}, but {ref_p.name} is one of {n}", "merge the shards of one run")
        if i in seen:
            raise FloseInputError(p, f"shard {i}/{n} is given twice (also {seen[i]})", "pass each shard once")
        seen[i] = p
        for key, what in (("inference_config", "inference settings"), ("settings", "checkpoint or data settings")):
            mine, theirs = _comparable(s[key]), _comparable(ref[key])
            if mine != theirs:
                diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
                raise FloseInputError(p, f"its {what} differ from {ref_p.name}'s ({', '.join(diff)})",
                                      "merge only shards run with the same checkpoint, data and settings")
    missing = sorted(set(range(n)) - set(seen))
    if missing:
        raise FloseInputError(None, f"shards {missing} of {n} are missing", f"pass all {n} shard CSVs")
    owner: dict[tuple[int, int], Path] = {}
    for p, s in zip(paths, sums):
        for k in s.get("image_keys", []):
            k = (int(k[0]), int(k[1]))
            if k in owner:
                raise FloseInputError(p, f"image {k} is also in {owner[k].name}", "merge the shards of one run")
            owner[k] = p
    rows = []
    for p in paths:
        for e in read_results_csv(p):
            k = (e.scene_id, e.im_id)
            if owner.get(k, p) != p:
                raise FloseInputError(p, f"image {k} has rows here and in {owner[k].name}", "merge the shards of one run")
            owner[k] = p
            rows.append(e)
    rows.sort(key=lambda e: (e.scene_id, e.im_id))  # stable: an image's rows keep their order
    write_results_csv(out_csv, rows)
    skipped = [p.with_name(p.name + ".skipped.jsonl") for p in paths]
    skipped = [q for q in skipped if q.is_file()]
    if skipped:
        atomic_write_bytes(out_csv.with_name(out_csv.name + ".skipped.jsonl"), b"".join(q.read_bytes() for q in skipped))
    add = lambda k: sum(s.get(k, 0) for s in sums)  # noqa: E731
    objs = add("objects_timed")
    stage_keys = sorted({k for s in sums for k in s.get("mean_seconds_per_object", {})})
    summary = {"images": add("images"), "resumed_images": add("resumed_images"), "estimates": len(rows),
               "failed": add("failed"), "low_confidence": add("low_confidence"), "skipped_images": add("skipped_images"),
               "skipped": add("skipped"), "skip_reasons": [r for s in sums for r in s.get("skip_reasons", [])][:5],
               "mean_seconds_per_object": {k: sum(s["mean_seconds_per_object"].get(k, 0.0) * s.get("objects_timed", 0)
                                                  for s in sums) / max(1, objs) for k in stage_keys},
               "objects_timed": objs,
               "mean_seconds_per_image": sum(s.get("mean_seconds_per_image", 0.0) * s.get("images", 0) for s in sums)
               / max(1, add("images")),
               "object_preparation_s": max(s.get("object_preparation_s", 0.0) for s in sums), "csv": str(out_csv),
               "inference_config": ref["inference_config"], "checkpoint": ref["checkpoint"], "settings": ref["settings"],
               "shard": None, "images_total": ref.get("images_total"), "merged_from": [str(p) for p in paths]}
    write_json(out_csv.with_name(out_csv.name + ".summary.json"), summary)
    return summary


