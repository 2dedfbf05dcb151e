"""A large synthetic test split for timing ``flose evaluate``, cheaply: the scenes of a rendered ``flose synth`` test
split repeated until it has at least ``--targets`` targets, plus a results CSV of the GT poses perturbed as in
``benchmarks/bench_eval_ab.py`` (up to 5 degrees, ~5 mm; one estimate per GT).

    flose synth --out SRC --scenes 10 --images-per-scene 10 --splits test --seed 2000
    python -m benchmarks.make_eval_split --src SRC --out DST --targets 10000
    /usr/bin/time -v flose evaluate --dataset DST --results DST/perturbed_synth-test.csv --out scores.json

Copy k of scene s gets scene id ``k * S + s`` (S = the source's scene count): its JSON files are copied, its image
folders (rgb, depth, masks) are symbolic links to the source's, the models folder is a link too. A copy has its
source's images and GT but its own random perturbations (drawn per copy), so the split exercises the evaluator at
scale, not new geometry.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

from benchmarks.bench_eval_ab import estimates
from flose.io.results import write_results_csv


def replicate(src: Path, out: Path, targets: int) -> int:
    """Write the repeated split under ``out``; returns its number of targets."""
    src_targets = json.loads((src / "test_targets_bop19.json").read_text())
    scenes = sorted(int(p.name) for p in (src / "test").iterdir() if p.name.isdigit())
    copies = max(1, math.ceil(targets / len(src_targets)))
    out.mkdir(parents=True, exist_ok=True)
    for name in ("models", "models_eval"):
        if (src / name).is_dir() and not (out / name).exists():
            (out / name).symlink_to((src / name).resolve())
    for f in src.glob("*.json"):
        if f.name != "test_targets_bop19.json":
            shutil.copy(f, out / f.name)
    all_targets = []
    for k in range(copies):
        for i, s in enumerate(scenes):
            new = k * len(scenes) + i
            d_src, d_out = src / "test" / f"{s:06d}", out / "test" / f"{new:06d}"
            d_out.mkdir(parents=True, exist_ok=True)
            for p in d_src.iterdir():
                if p.is_dir():
                    if not (d_out / p.name).exists():
                        (d_out / p.name).symlink_to(p.resolve())
                else:
                    shutil.copy(p, d_out / p.name)
            all_targets += [dict(t, scene_id=new) for t in src_targets if t["scene_id"] == s]
    (out / "test_targets_bop19.json").write_text(json.dumps(all_targets))
    return len(all_targets)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", type=Path, required=True, help="a flose synth dataset with a test split")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--targets", type=int, default=10000)
    a = ap.parse_args()
    n = replicate(a.src, a.out, a.targets)
    ests = estimates(a.out, "synth")
    csv = a.out / "perturbed_synth-test.csv"
    write_results_csv(csv, ests)
    print(json.dumps({"targets": n, "estimates": len(ests), "results": str(csv)}))


if __name__ == "__main__":
    main()
