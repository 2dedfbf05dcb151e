"""Real TUD-L scan/model pairs (``../shared/data/real/tudl_pairs``): random rigid starts, pose errors per pair.

    python benchmarks/bench_tudl.py [--starts 10] [--method fpfh+icp] [--out tudl.json]

The pairs are geometry only (no RGB, no mesh: 5000 sampled model points with normals), in RPF's normalised
frame (~256.3 mm per unit; the GT is the identity). Each scan gets ``--starts`` random rotations (uniform)
and translations (up to one diameter); the solver registers it back onto the model points. Success = within
5 deg and 2 % of the diameter of the given alignment, or of its ICP-refined version (point-to-plane ICP from
the identity; several frog alignments are themselves a few % off, see the pairs' README).

Flose's learned path needs an instance model trained on renders of the object's mesh; the pairs ship no mesh,
so only the correspondence-free solvers run here (``fpfh+icp``, the classic baseline the issue compares with).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from flose.geometry.rigid import random_rotation, rotation_angle_deg
from flose.registration import solve_pose
from flose.registration.types import SolverParams

MM_PER_UNIT = 256.3


def read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    pc = trimesh.load(str(path), process=False)
    v = np.asarray(pc.vertices, dtype=np.float64)
    raw = pc.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    n = np.stack([np.asarray(raw[k]).ravel() for k in ("nx", "ny", "nz")], 1) if raw is not None else None
    return v, n


def refined_gt(scan, model, model_n, diameter) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-plane ICP from the identity with a 5 %-of-diameter threshold (the README's check)."""
    import open3d as o3d

    s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan))
    m = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model))
    m.normals = o3d.utility.Vector3dVector(model_n)
    r = o3d.pipelines.registration.registration_icp(
        s, m, 0.05 * diameter, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=200))
    return r.transformation[:3, :3].copy(), r.transformation[:3, 3].copy()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=Path("../shared/data/real/tudl_pairs"))
    ap.add_argument("--starts", type=int, default=10)
    ap.add_argument("--method", default="fpfh+icp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    pairs = sorted(p for p in a.root.glob("*/*") if (p / "scan_points.ply").is_file())
    if not pairs:
        raise SystemExit(f"no pairs under {a.root} (they come with ../shared)")
    rng = np.random.default_rng(a.seed)
    rows = []
    for p in pairs:
        model, model_n = read_ply_points(p / "model_points.ply")
        scan, _ = read_ply_points(p / "scan_points.ply")
        model, idx = np.unique(model, axis=0, return_index=True)
        model_n = model_n[idx]
        from scipy.spatial.distance import pdist
        from scipy.spatial import ConvexHull

        diameter = float(pdist(model[ConvexHull(model).vertices]).max())
        params = SolverParams().in_units(MM_PER_UNIT)  # the paper's 1 cm thresholds in these units
        R_ref, t_ref = refined_gt(scan, model, model_n, diameter)
        ok_given = ok_ref = 0
        secs = []
        errs = []
        for _ in range(a.starts):
            Rs = random_rotation(rng)
            ts = rng.uniform(-1, 1, 3) * diameter
            moved = scan @ Rs.T + ts  # what the solver sees
            t0 = time.perf_counter()
            res = solve_pose(moved, None, model, a.method, Q_normals=model_n, params=params, diameter=diameter)
            secs.append(time.perf_counter() - t0)
            # estimated scan->model map = res.R @ (Rs x + ts) + res.t; compare with identity / refined
            R_est = res.R @ Rs
            t_est = res.R @ ts + res.t
            c = scan.mean(0)
            for (Rg, tg), tag in (((np.eye(3), np.zeros(3)), "given"), ((R_ref, t_ref), "refined")):
                rot = rotation_angle_deg(R_est, Rg)
                shift = np.linalg.norm((R_est @ c + t_est) - (Rg @ c + tg)) / diameter
                good = rot < 5 and shift < 0.02
                if tag == "given":
                    ok_given += good
                    errs.append((rot, shift))
                else:
                    ok_ref += good
        rows.append({"pair": f"{p.parent.name}/{p.name}", "diameter_units": diameter,
                     "success_given": ok_given / a.starts, "success_refined": ok_ref / a.starts,
                     "success_either": max(ok_given, ok_ref) / a.starts,
                     "median_rot_err_deg": float(np.median([e[0] for e in errs])),
                     "median_shift_pct": float(100 * np.median([e[1] for e in errs])),
                     "seconds_per_start": float(np.mean(secs))})
        print(json.dumps(rows[-1]), flush=True)
    summary = {"method": a.method, "starts_per_pair": a.starts, "pairs": rows,
               "mean_success_given": float(np.mean([r["success_given"] for r in rows])),
               "mean_success_either": float(np.mean([r["success_either"] for r in rows])),
               "pairs_majority_success": int(sum(r["success_either"] > 0.5 for r in rows))}
    print(json.dumps({k: v for k, v in summary.items() if k != "pairs"}, indent=1))
    if a.out:
        a.out.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
