"""What the pipeline benchmarks share: the estimator built from command-line settings, the requests of a split, the
ground truth per request key, the "best of H" selector that knows it, and scoring a run's rows as BOP does.

The benchmarks run from the repository root as modules (``python -m benchmarks.NAME``), so they import this file
as ``benchmarks.common`` and the diagnostics as ``tests.helpers.*``.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from flose.eval.evaluate import evaluate_results
from flose.eval.metrics import mssd
from flose.geometry.symmetry import symmetry_transformations
from flose.inference.config import InferenceConfig
from flose.inference.dataset import image_requests
from flose.inference.estimator import PoseEstimator
from flose.inference.selection import Hypothesis, ObjectView
from flose.io.bop import BopDataset
from flose.io.results import write_results_csv
from flose.types import Estimate
from tests.helpers.oracles import MixedProposer, NullProposer, OracleProposer

#: Where T_hat comes from in a benchmark run (``--proposals``): the flow model, a null proposal (T turned at
#: random about its centroid: what the rest of the pipeline makes of proposals that know only the position), or
#: the ground truth with outliers (what the rest of the pipeline allows), or "mixed": the flow with every other
#: hypothesis a null one (whether random starts add coverage the flow lacks).
PROPOSALS = ("flow", "null", "mixed", "oracle")
#: Fraction of the oracle's rows moved to random places.
ORACLE_OUTLIERS = 0.3
#: The real test sets under ``--real`` (each skipped with a message when absent).
REAL_SETS = ("lmo", "tyol")


# ------------------------------------------------------------------------------------------ command line
def base_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The arguments every pipeline benchmark takes: --checkpoint, --dataset, --out, --real, --threads."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--checkpoint", default=None, help="a `flose train` run (default: the packaged checkpoint)")
    ap.add_argument("--dataset", type=Path, default=None,
                    help="synthetic BOP split to run on (default: the demo's, generated into OUT/synth if absent)")
    ap.add_argument("--out", type=Path, default=Path("bench_out"))
    ap.add_argument("--real", type=Path, default=Path("../shared/data/real"), help="folder of the real lmo/ and tyol/ sets")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    return ap


def inference_config(preset: str = "paper", **settings) -> InferenceConfig:
    """``InferenceConfig.preset(preset)`` with the settings that are not None replaced (CLI flags left out are None)."""
    return InferenceConfig.preset(preset, **{k: v for k, v in settings.items() if v is not None})


def make_proposer(kind: str, gt: dict | None = None, seed: int = 0, outliers: float = ORACLE_OUTLIERS):
    """The estimator's proposer for ``--proposals KIND`` (None: the flow model)."""
    if kind == "flow":
        return None
    if kind == "null":
        return NullProposer(seed)
    if kind == "oracle":
        if gt is None:
            raise ValueError("oracle proposals need the ground truth")
        return OracleProposer(gt, outliers, seed)
    raise SystemExit(f"unknown proposals {kind!r}: use one of {', '.join(PROPOSALS)}")


def make_estimator(checkpoint, config: InferenceConfig, *, proposals: str = "flow", gt: dict | None = None,
                   allow_unseen: bool = False, outliers: float = ORACLE_OUTLIERS) -> PoseEstimator:
    """A :class:`PoseEstimator` with its proposer chosen by ``proposals`` (see :data:`PROPOSALS`)."""
    est = PoseEstimator(checkpoint, config, allow_unseen=allow_unseen,
                        proposer=None if proposals == "mixed" else make_proposer(proposals, gt, config.seed, outliers))
    if proposals == "mixed":  # every other hypothesis a random turn of T instead of the flow's
        est.proposer = MixedProposer(est.proposer, config.seed)
    return est


def synthetic_split(out: Path, dataset: Path | None = None) -> Path:
    """``dataset``, or the demo's synthetic test split (built-in objects, seed 1000, 3 x 5 images) in ``OUT/synth``,
    generated when absent."""
    if dataset is not None:
        return Path(dataset)
    from flose.synth import generate_dataset

    root = Path(out) / "synth"
    if not (root / "test").is_dir():
        generate_dataset(root, scenes=3, images_per_scene=5, seed=1000, splits=("test",), overwrite=True)
    return root


def real_sets(real: Path, names: Sequence[str] = REAL_SETS) -> list[tuple[str, Path]]:
    """(name, root) of the real sets found under ``real``; a message for each one that is not."""
    found = []
    for nm in names:
        if (Path(real) / nm / "test").is_dir():
            found.append((nm, Path(real) / nm))
        else:
            print(f"skipping real {nm}: {Path(real) / nm / 'test'} not found (run from the repo root or pass --real)",
                  flush=True)
    return found


# ------------------------------------------------------------------------------------------ data
def gt_lookup(ds: BopDataset, split: str = "test") -> dict:
    """Request key (scene_id, im_id, obj_id, gt_id) -> GT (R (3,3), t (3,) mm), model -> camera."""
    return {(sc, im, g.obj_id, g.gt_id): (g.R, g.t) for sc in ds.scene_ids(split)
            for im, gts in ds.scene_gt(split, sc).items() for g in gts}


def symmetries(ds: BopDataset) -> dict:
    """obj_id -> (Rs, ts), the symmetry transformations MSSD minimises over."""
    return {o: symmetry_transformations(ds.models_info[o].symmetries) for o in ds.models_info}


def split_images(ds: BopDataset, split: str = "test", max_images: int | None = None) -> dict:
    """(scene_id, im_id) -> the targets of that image, for the first ``max_images`` target images (all: None)."""
    by_image = defaultdict(list)
    for tg in ds.targets(split):
        by_image[(tg.scene_id, tg.im_id)].append(tg)
    return {k: by_image[k] for k in sorted(by_image)[: max_images or None]}


def collect(est: PoseEstimator, ds: BopDataset, split: str = "test", max_images: int | None = None) -> list[tuple]:
    """Run the estimator image by image on the GT visible masks: list of (request, estimate, image_seconds). The
    objects are prepared first (query features: once per mesh, as BOP onboarding), outside the timed images."""
    images = split_images(ds, split, max_images)
    for o in sorted({tg.obj_id for tgs in images.values() for tg in tgs}):
        est.prepare_object(ds.model(o), ds.models_info[o].diameter)
    out = []
    for (sc, im), tgs in images.items():
        _, reqs, _ = image_requests(ds, split, sc, im, tgs, "gt", None)
        t0 = time.perf_counter()
        ests = est.estimate(reqs)
        dt = time.perf_counter() - t0
        out += [(r, e, dt) for r, e in zip(reqs, ests)]
    return out


# ------------------------------------------------------------------------------------------ scores
def rows_of(items) -> list[tuple]:
    """Scoring rows (key, R, t, score, image_seconds) of :func:`collect`'s items; a failed estimate gives no row
    (BOP counts it as a miss), as in ``flose predict``."""
    return [(r.key, e.R, e.t, e.score, dt) for r, e, dt in items if e.ok]


def stage_seconds(items, stages: Sequence[str] = ("encoder", "flow", "solver", "verify", "total")) -> dict:
    """Mean seconds per object of each stage."""
    return {k: float(np.mean([e.times.get(k, 0) for _, e, _ in items])) if items else 0.0 for k in stages}


def score(ds_root, rows, path, split: str = "test", subset: bool = False) -> dict:
    """rows: (key (sc, im, obj, gt), R, t, score, image_seconds) -> the BOP19 average recalls, via a results CSV at
    ``path``. subset: score only the targets of the images that have rows (a run on the first images of a split),
    else all targets of the split."""
    write_results_csv(path, [Estimate(k[0], k[1], k[2], float(s), R, t, float(dt)) for k, R, t, s, dt in rows])
    images = {(k[0], k[1]) for k, *_ in rows} if subset else None
    sc = evaluate_results(ds_root, split, path, progress=False, images=images)
    return {k: sc[k] for k in ("bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
                               "bop19_average_recall_mspd")}


def mssd_over_diameter(view_or_request, R, t, gt: dict, syms: dict) -> float:
    """MSSD of the pose (R, t) to the request's ground truth, in diameters."""
    r = getattr(view_or_request, "request", view_or_request)
    Rg, tg = gt[r.key]
    Rs, ts = syms[int(r.model.obj_id)]
    return float(mssd(R, t, Rg, tg, r.model.vertices, Rs, ts) / r.diameter)


class BestOfH:
    """Diagnostic selector (:class:`flose.inference.selection.Selector`): ranks an object's hypotheses by their
    MSSD to the ground truth, lowest first: what a verifier that knew the MSSD would pick from the same samples
    (not an exact AR ceiling, since AR also scores VSD and MSPD). gt: request key -> (R, t); syms: obj_id -> (Rs, ts)
    (:func:`symmetries`)."""

    name = "best-of-H"

    def __init__(self, gt: dict, syms: dict):
        self.gt, self.syms = gt, syms

    def keys(self, view: ObjectView, hyps: Sequence[Hypothesis]) -> list[tuple]:
        return [(h.pose.ok, -mssd_over_diameter(view, *h.pose.model_to_camera(), self.gt, self.syms) if h.pose.ok
                 else -np.inf) for h in hyps]


def train_phase(model, phase: str):
    """Set ``model`` up for one training phase as the trainer does (only that phase's network trains; the frozen
    encoder stays in eval mode during the flow phase); returns the trainable module."""
    trainable = model.encoder if phase == "encoder" else model.flow
    for p in model.parameters():
        p.requires_grad_(False)
    for p in trainable.parameters():
        p.requires_grad_(True)
    model.train()
    if phase == "flow":
        model.encoder.eval()
    return trainable
