"""Copy the committed subset of the BOP metric test vectors from ../shared/testvectors.

    python tests/data/make_subset.py [--src ../shared/testvectors]

Copies files only; every number comes from the shared vectors (computed by the official BOP toolkit).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path

HERE = Path(__file__).resolve().parent
# Objects 1 (L-block, no symmetry), 2 (box, discrete) and 3 (cylinder, continuous + discrete, off-origin axis).
OBJ_IDS = (1, 2, 3)
# exact, symmetric, small, moderate and gross errors, and both eval_calc_errors.py shortcuts (spheres not
# overlapping; sphere projections not overlapping).
IM_IDS = (0, 1, 10, 17, 18, 20, 21, 26, 34, 38, 41, 42, 45, 52, 57, 59)


def _dump(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--src", type=Path, default=HERE.parents[2] / "shared" / "testvectors")
    src = ap.parse_args().src

    # bop_metrics: all of cases.json / aggregate.json / models_info.json (small; the aggregation needs all 80
    # cases), the models of OBJ_IDS and the depth + renders of IM_IDS.
    s, d = src / "bop_metrics", HERE / "bop_metrics"
    for sub in ("models", "depth", "renders"):
        shutil.rmtree(d / sub, ignore_errors=True)
        (d / sub).mkdir(parents=True)
    for name in ("cases.json", "aggregate.json", "models_info.json"):
        shutil.copyfile(s / name, d / name)
    for o in OBJ_IDS:
        shutil.copyfile(s / "models" / f"obj_{o:06d}.ply", d / "models" / f"obj_{o:06d}.ply")
    for im in IM_IDS:
        shutil.copyfile(s / "depth" / f"{im:06d}.png", d / "depth" / f"{im:06d}.png")
        for w in ("gt", "est"):
            shutil.copyfile(s / "renders" / f"{im:06d}_{w}.png", d / "renders" / f"{im:06d}_{w}.png")

    # bop_metrics_dataset: the images IM_IDS only (targets, GT, cameras, depth, estimates), models_eval of OBJ_IDS.
    s, d = src / "bop_metrics_dataset", HERE / "bop_metrics_dataset"
    shutil.rmtree(d, ignore_errors=True)
    keep = {str(i) for i in IM_IDS}
    info = json.loads((s / "models_eval" / "models_info.json").read_text())
    _dump({k: v for k, v in info.items() if int(k) in OBJ_IDS}, d / "models_eval" / "models_info.json")
    for o in OBJ_IDS:
        shutil.copyfile(s / "models_eval" / f"obj_{o:06d}.ply", d / "models_eval" / f"obj_{o:06d}.ply")
    targets = json.loads((s / "test_targets_bop19.json").read_text())
    _dump([t for t in targets if t["im_id"] in IM_IDS], d / "test_targets_bop19.json")
    for name in ("scene_camera.json", "scene_gt.json", "scene_gt_info.json"):
        data = json.loads((s / "test" / "000001" / name).read_text())
        _dump({k: v for k, v in data.items() if k in keep}, d / "test" / "000001" / name)
    (d / "test" / "000001" / "depth").mkdir(parents=True)
    for im in IM_IDS:
        shutil.copyfile(s / "test" / "000001" / "depth" / f"{im:06d}.png", d / "test" / "000001" / "depth" / f"{im:06d}.png")
    with open(s / "results" / "vectors_bop-test.csv", newline="") as f:
        rows = list(csv.reader(f))
    (d / "results").mkdir(parents=True)
    with open(d / "results" / "vectors_bop-test.csv", "w", newline="") as f:
        csv.writer(f, lineterminator="\n").writerows([rows[0]] + [r for r in rows[1:] if int(r[1]) in IM_IDS])


if __name__ == "__main__":
    main()
