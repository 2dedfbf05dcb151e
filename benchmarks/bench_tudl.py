"""Real TUD-L scan/model pairs (``../shared/data/real/tudl_pairs``): random rigid starts, pose errors per pair.

    python -m benchmarks.bench_tudl [--starts 10] [--method fpfh+icp] [--pairs N] [--out tudl.json]

The pairs are geometry only (no RGB, no mesh: 5000 sampled model points with normals), in RPF's normalised
frame (~256.3 mm per unit; the GT is the identity). Each scan gets ``--starts`` random rotations (uniform)
and translations (up to one diameter); the solver registers it back onto the model points. Success = within
5 deg and 2 % of the diameter of the given alignment, or of its ICP-refined version (point-to-plane ICP from
the identity; several frog alignments are themselves a few % off, see the pairs' README).

``--method flose --checkpoint RUN`` runs the Flose pipeline (a geometry-only run, ``flose train --no-appearance``:
the pairs have no RGB) on a simulated sensor view of each scan: the camera looks at the scan from the side its
surface faces (the mean outward model normal at the scan points, i.e. where the depth camera stood), at a random
roll about the viewing axis and a random distance of 600-900 mm (the random rigid motion); the scan points are
splatted into a depth image of a virtual pinhole camera (f chosen so neighbouring scan points land on
neighbouring pixels), the mask is the closed footprint of the splats, and outside it the camera sees a background
plane one object extent behind the centroid (the pairs keep only the object's points; without a background the
depth check cannot tell a pose from its turn). The estimator sees only the depth image,
the mask and a mesh (mm):

- ``--models DIR`` (the instance-level protocol): the dragon and frog meshes the checkpoint was trained on,
  built by ``python -m benchmarks.tudl_meshes`` from the pairs' CAD point samples (``model_points.ply``: samples
  of the objects' models, which an instance-level method may train on; the scans are never trained on). The
  training data is ``flose synth --models DIR`` renders of those meshes; the checkpoint is a geometry-only run
  (``flose train --no-appearance``). Commands: docs/results.md#tud-l.
- without ``--models``: an Open3D Poisson reconstruction of each pair's own model points, a mesh the checkpoint
  has never seen (``allow_unseen``): a model trained on other objects, plus the refinement stage (``--refine``)
  that does not depend on the flow being right.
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


def load_pair(p: Path):
    """(model points, their normals, scan points, diameter, refined-GT R, t) of one pair folder (units)."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    model, model_n = read_ply_points(p / "model_points.ply")
    scan, _ = read_ply_points(p / "scan_points.ply")
    model, idx = np.unique(model, axis=0, return_index=True)
    model_n = model_n[idx]
    diameter = float(pdist(model[ConvexHull(model).vertices]).max())
    R_ref, t_ref = refined_gt(scan, model, model_n, diameter)
    return model, model_n, scan, diameter, R_ref, t_ref


class PairTally:
    """Successes of one pair's starts: within 5 deg and 2 % of the diameter of the given alignment (identity) or
    of its ICP-refined version; errors against the given one."""

    def __init__(self, name: str, scan: np.ndarray, diameter: float, R_ref: np.ndarray, t_ref: np.ndarray):
        self.name, self.c, self.diameter, self.ref = name, scan.mean(0), diameter, (R_ref, t_ref)
        self.ok_given = self.ok_ref = 0
        self.errs, self.secs = [], []

    def add(self, R_est: np.ndarray, t_est: np.ndarray, seconds: float) -> None:
        """R_est, t_est: the estimated scan -> model map (units)."""
        self.secs.append(seconds)
        for (Rg, tg), tag in (((np.eye(3), np.zeros(3)), "given"), (self.ref, "refined")):
            rot = rotation_angle_deg(R_est, Rg)
            shift = np.linalg.norm((R_est @ self.c + t_est) - (Rg @ self.c + tg)) / self.diameter
            good = rot < 5 and shift < 0.02
            if tag == "given":
                self.ok_given += good
                self.errs.append((rot, shift))
            else:
                self.ok_ref += good

    def row(self) -> dict:
        n = len(self.secs)
        return {"pair": self.name, "diameter_units": self.diameter,
                "success_given": self.ok_given / n, "success_refined": self.ok_ref / n,
                "success_either": max(self.ok_given, self.ok_ref) / n,
                "median_rot_err_deg": float(np.median([e[0] for e in self.errs])),
                "median_shift_pct": float(100 * np.median([e[1] for e in self.errs])),
                "seconds_per_start": float(np.mean(self.secs))}


def poisson_mesh(points_mm: np.ndarray, normals: np.ndarray, obj_id: int, trim: float = 0.05):
    """ObjectModel (mm) from oriented points: Open3D screened Poisson (depth 8), the ``trim`` share of vertices
    with the lowest density (the fringe no sample supports) removed."""
    import open3d as o3d

    from flose.types import ObjectModel

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_mm))
    pc.normals = o3d.utility.Vector3dVector(normals)
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=8)
    dens = np.asarray(dens)
    mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim))
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return ObjectModel(obj_id, np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles, dtype=np.int64),
                       np.asarray(mesh.vertex_normals, dtype=np.float64))


def virtual_view(scan_mm, view_dir, rng, width=640, height=480):
    """Camera looking at the scan from ``view_dir`` (unit, object -> camera, model frame), random roll, distance
    600-900 mm. Returns (depth (H, W) float32 mm, mask (H, W) bool, K (3, 3), R_m2c (3, 3), t_m2c (3,) mm)."""
    from scipy.ndimage import binary_closing, binary_fill_holes

    c = scan_mm.mean(0)
    dist = rng.uniform(600.0, 900.0)
    z = -view_dir / np.linalg.norm(view_dir)  # camera z axis points from the camera to the object
    a = rng.normal(size=3)
    x = np.cross(z, a)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in the model frame
    t = -R @ (c - dist * z)
    p = scan_mm @ R.T + t
    from scipy.spatial import cKDTree

    u_pts = np.unique(scan_mm, axis=0)
    spacing = float(np.median(cKDTree(u_pts).query(u_pts, k=2)[0][:, 1]))
    f = dist / spacing  # one pixel per median point spacing
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    u = np.round(f * p[:, 0] / p[:, 2] + width / 2).astype(int)
    v = np.round(f * p[:, 1] / p[:, 2] + height / 2).astype(int)
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    depth = np.full((height, width), np.inf, dtype=np.float32)
    np.minimum.at(depth, (v[ok], u[ok]), p[ok, 2].astype(np.float32))
    depth[~np.isfinite(depth)] = 0.0
    mask = binary_fill_holes(binary_closing(depth > 0, iterations=2))
    # the pairs keep only the object's points; a real depth image also sees what lies behind the object (support,
    # room), which is what tells a pose from its turn. Background: a fronto-parallel plane one object extent
    # behind the centroid, seen everywhere outside the mask.
    extent = float(np.ptp(p, axis=0).max())
    depth[~mask] = dist + extent
    return depth, mask, K, R, t


def run_flose(a, pairs, rng) -> list[dict]:
    from scipy.spatial import cKDTree

    from benchmarks.common import inference_config, make_estimator
    from flose.inference.types import PoseRequest
    from flose.types import Camera

    cfg = inference_config("paper", steps=a.steps, hypotheses=a.hypotheses, select="depth", threads=1, points=a.points,
                           refine=a.refine)
    # --models: the meshes the checkpoint was trained on (benchmarks.tudl_meshes); the estimator then refuses a mesh
    # it does not know. Without it, every pair gets its own Poisson mesh and the checkpoint sees an unseen object.
    est = make_estimator(a.checkpoint, cfg, proposals="oracle" if a.oracle else a.proposals, gt={},
                         allow_unseen=a.models is None)
    meshes = {}
    if a.models is not None:
        from flose.io.mesh import load_mesh

        meshes = {o: load_mesh(a.models / f"obj_{o:06d}.ply", o) for o in (1, 2)}
    if est.cfg.use_appearance:
        raise SystemExit(f"{a.checkpoint} uses appearance features; the pairs have no RGB: pass a --no-appearance run")
    rows = []
    for k, p in enumerate(pairs):
        model, model_n, scan, diameter, R_ref, t_ref = load_pair(p)
        tally = PairTally(f"{p.parent.name}/{p.name}", scan, diameter, R_ref, t_ref)
        obj = int(p.parent.name)
        mesh = meshes[obj] if meshes else poisson_mesh(model * MM_PER_UNIT, model_n, obj_id=100 + k)
        _, nn = cKDTree(model).query(scan)
        view = model_n[nn].mean(0)  # the side the scanned surface faces: where the sensor stood
        for s in range(a.starts):
            depth, mask, K, Rc, tc = virtual_view(scan * MM_PER_UNIT, view / np.linalg.norm(view), rng)
            req = PoseRequest(depth, Camera(K, depth.shape[1], depth.shape[0]), mesh, diameter * MM_PER_UNIT, mask=mask,
                              key=(k, s))
            if a.oracle:  # the oracle proposer's ground truth, request by request
                est.proposer.gt[req.key] = (Rc, tc)
            t0 = time.perf_counter()
            (e,) = est.estimate([req])
            # estimated scan -> model map, normalised units: x_m = R_e^T (x_cam - t_e), x_cam = Rc x + tc
            tally.add(e.R.T @ Rc, e.R.T @ (tc - e.t) / MM_PER_UNIT, time.perf_counter() - t0)
        rows.append(tally.row())
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, default=Path("../shared/data/real/tudl_pairs"))
    ap.add_argument("--starts", type=int, default=10)
    ap.add_argument("--method", default="fpfh+icp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=None, help="the first N pairs only (quick runs)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--checkpoint", default=None, help="--method flose: a geometry-only (--no-appearance) run")
    ap.add_argument("--models", type=Path, default=None, help="--method flose: the models folder the checkpoint was "
                    "trained on (python -m benchmarks.tudl_meshes --out DIR); default: a Poisson mesh per pair, unseen")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--hypotheses", type=int, default=16)
    ap.add_argument("--points", type=int, default=None)
    ap.add_argument("--refine", type=int, default=0, help="refinement (see the module docstring: it hurts on these simulated views)")
    ap.add_argument("--oracle", action="store_true", help="--method flose: the flow replaced by the ground truth "
                    "(30 %% outliers): checks the harness (views, frames, errors) independently of the model")
    ap.add_argument("--proposals", default="flow", help="--method flose: flow | null | mixed (every other hypothesis "
                    "a random turn of T: benchmarks.common.PROPOSALS)")
    a = ap.parse_args()
    pairs = sorted(p for p in a.root.glob("*/*") if (p / "scan_points.ply").is_file())[: a.pairs or None]
    if not pairs:
        raise SystemExit(f"no pairs under {a.root} (they come with ../shared)")
    rng = np.random.default_rng(a.seed)
    rows = run_flose(a, pairs, rng) if a.method == "flose" else []
    for p in (pairs if a.method != "flose" else []):
        model, model_n, scan, diameter, R_ref, t_ref = load_pair(p)
        params = SolverParams().in_units(MM_PER_UNIT)  # the paper's 1 cm thresholds in these units
        tally = PairTally(f"{p.parent.name}/{p.name}", scan, diameter, R_ref, t_ref)
        for _ in range(a.starts):
            Rs = random_rotation(rng)
            ts = rng.uniform(-1, 1, 3) * diameter
            moved = scan @ Rs.T + ts  # what the solver sees
            t0 = time.perf_counter()
            res = solve_pose(moved, None, model, a.method, Q_normals=model_n, params=params, diameter=diameter)
            # estimated scan->model map = res.R @ (Rs x + ts) + res.t
            tally.add(res.R @ Rs, res.R @ ts + res.t, time.perf_counter() - t0)
        rows.append(tally.row())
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
