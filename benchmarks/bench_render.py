"""Ray-casting speed: full 640x480 depth, depth in the projected bounding sphere, and shaded RGB (real LM-O can).

    python -m benchmarks.bench_render [--repeats 10]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flose.io.bop import BopDataset
from flose.geometry.camera import sphere_bbox
from flose.geometry.render import Renderer

ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "lmo"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    a = ap.parse_args()
    ds = BopDataset(ROOT)
    fr = ds.frame("test", 2, 3, rgb=False, depth=False)
    g, K, m = fr.gts[0], fr.camera.K, ds.model(5)
    r = Renderer([m])
    win = sphere_bbox(g.t, float(np.linalg.norm(m.vertices, axis=1).max()), K, 640, 480)
    cases = {
        "depth_full_640x480": lambda: r.render_depth(5, g.R, g.t, K, 640, 480),
        "depth_sphere_window": lambda: r.render_depth(5, g.R, g.t, K, 640, 480, window=win),
        "shaded_full_640x480": lambda: r.render(K, 640, 480, [(5, g.R, g.t)], shade=True),
    }
    res = {}
    for name, fn in cases.items():
        fn()
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        res[name + "_ms"] = 1000 * float(np.median(ts))
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
