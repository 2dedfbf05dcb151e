"""Throughput of the synthetic BOP generator (flose.synth) at 640 x 480.

    python -m benchmarks.bench_synth [--scenes 2] [--images 10] [--width 640 --height 480] [--out DIR]

Prints images/s per split and overall (wall clock, including writing every file), and the
process CPU time per image (less sensitive to other load on the machine).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from flose.synth import SynthConfig, generate_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2, help="scenes per split")
    ap.add_argument("--images", type=int, default=10, help="images per scene")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--splits", default="train_pbr,test")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one, removed)")
    args = ap.parse_args()
    cfg = SynthConfig(width=args.width, height=args.height)
    splits = tuple(s for s in args.splits.split(",") if s)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or os.path.join(tmp, "synth")
        import flose.synth.objects  # noqa: F401  (imports outside the timing)
        import open3d  # noqa: F401
        import trimesh  # noqa: F401

        c0 = time.process_time()
        stats = generate_dataset(out, scenes=args.scenes, images_per_scene=args.images, seed=args.seed,
                                 splits=splits, config=cfg, progress=False)
        cpu = time.process_time() - c0
    print(f"synthetic BOP data, {args.width}x{args.height}, {args.scenes} scenes x {args.images} images per split, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    for split, s in stats["splits"].items():
        print(f"  {split:>10}: {s['images']} images, {s['instances']} GT instances, {s['seconds']:.2f} s, "
              f"{s['images_per_second']:.2f} images/s")
    print(f"  overall: {stats['images']} images in {stats['seconds']:.2f} s (model setup {stats['setup_seconds']:.2f} s) = "
          f"{stats['images_per_second']:.2f} images/s; process CPU {cpu / stats['images']:.3f} s/image (setup included)")


if __name__ == "__main__":
    main()
