"""Meshes of the two TUD-L objects (dragon, frog) from the CAD point samples of ``../shared/data/real/tudl_pairs``.

    python -m benchmarks.tudl_meshes --out data/tudl_models [--root ../shared/data/real/tudl_pairs]

The pairs' ``model_points.ply`` files are 5000 samples (with normals) of each object's CAD model, in RPF's
normalised frame (~256.3 mm per unit, see the pairs' README). An instance-level method may train on its objects'
models, so this script turns them into a BOP ``models/`` folder a user can hand to ``flose synth --models``:

- the samples of one object are the same in all its ``train*`` folders; that file is the source (the ``val*``
  folders hold resamplings of the same model and are not used);
- duplicates dropped, points scaled to mm, Open3D screened Poisson (depth 8), the 30 % lowest-density vertices
  (the surface Poisson invents where no sample supports it) removed: of depth 6/7/8 and trims 5/15/30 %, the
  combination with the smallest 95th percentiles both ways (with 5 %, 6.6 % (dragon) and 9.7 % (frog) of the
  diameter from mesh to samples);
- each mesh is checked against its samples: the distances from the samples to the mesh surface and from 20,000
  points sampled on the mesh to the samples, as a share of the diameter. A mesh whose 95th percentile is above
  3 % of the diameter is refused (a bad reconstruction would train a model on the wrong shape).
- ``models_info.json`` (diameter, extents; no symmetries: the dragon and the frog have none) is written by
  ``flose synth`` when it imports the folder.

The scans (``scan_points.ply``) are never read here: they are the test data of ``benchmarks.bench_tudl``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.bench_tudl import MM_PER_UNIT, poisson_mesh, read_ply_points
from flose.io.mesh import save_ply

OBJECTS = {1: "dragon", 2: "frog"}
TRIM = 0.3
MAX_P95 = 0.03  # refuse a mesh farther than this share of the diameter from its samples (95th percentile)


def source_samples(root: Path, obj_id: int) -> Path:
    """The ``model_points.ply`` shared by the object's ``train*`` pairs (checked identical)."""
    files = sorted((root / f"{obj_id:06d}").glob("train*/model_points.ply"))
    if not files:
        raise SystemExit(f"no {root}/{obj_id:06d}/train*/model_points.ply (the pairs come with ../shared)")
    first = files[0].read_bytes()
    if any(f.read_bytes() != first for f in files[1:]):
        raise SystemExit(f"the train* model samples of object {obj_id} differ; expected one shared file")
    return files[0]


def mesh_check(model, points_mm: np.ndarray, diameter: float, n: int = 20000, seed: int = 0) -> dict:
    """Samples -> mesh surface and mesh samples -> samples distances (share of the diameter)."""
    import trimesh
    from scipy.spatial import cKDTree

    tm = trimesh.Trimesh(model.vertices, model.faces, process=False)
    on_mesh, _ = trimesh.sample.sample_surface(tm, n, seed=seed)
    d_mesh_to_pts = cKDTree(points_mm).query(on_mesh)[0] / diameter
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(model.vertices.astype(np.float32)), o3d.core.Tensor(model.faces.astype(np.uint32)))
    d_pts_to_mesh = scene.compute_distance(o3d.core.Tensor(points_mm.astype(np.float32))).numpy() / diameter
    return {"samples_to_mesh_median": float(np.median(d_pts_to_mesh)),
            "samples_to_mesh_p95": float(np.quantile(d_pts_to_mesh, 0.95)),
            "mesh_to_samples_median": float(np.median(d_mesh_to_pts)),
            "mesh_to_samples_p95": float(np.quantile(d_mesh_to_pts, 0.95)),
            "vertices": len(model.vertices), "faces": len(model.faces),
            "watertight": bool(tm.is_watertight)}


def build(root: Path, out: Path) -> dict:
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    report = {"source": str(root), "mm_per_unit": MM_PER_UNIT, "objects": {}}
    for obj_id, name in OBJECTS.items():
        src = source_samples(root, obj_id)
        pts, nrm = read_ply_points(src)
        pts, idx = np.unique(pts, axis=0, return_index=True)
        pts_mm, nrm = pts * MM_PER_UNIT, nrm[idx]
        diameter = float(pdist(pts_mm[ConvexHull(pts_mm).vertices]).max())
        model = poisson_mesh(pts_mm, nrm, obj_id, trim=TRIM)
        check = mesh_check(model, pts_mm, diameter)
        check.update(name=name, samples=str(src), diameter_mm=diameter)
        report["objects"][obj_id] = check
        print(json.dumps({obj_id: check}), flush=True)
        if max(check["samples_to_mesh_p95"], check["mesh_to_samples_p95"]) > MAX_P95:
            raise SystemExit(f"object {obj_id}: the Poisson mesh is more than {MAX_P95:.0%} of the diameter from its "
                             "samples (95th percentile); not written")
        save_ply(model, out / f"obj_{obj_id:06d}.ply")
    (out / "mesh_check.json").write_text(json.dumps(report, indent=1))
    return report


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, default=Path("../shared/data/real/tudl_pairs"))
    ap.add_argument("--out", type=Path, required=True, help="BOP models folder to write (obj_000001.ply, ...)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    build(a.root, a.out)


if __name__ == "__main__":
    main()
