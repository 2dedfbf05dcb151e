"""Mesh files: PLY/OBJ/... read via trimesh into :class:`ObjectModel` (millimetres), and PLY writers
(meshes and coloured point clouds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flose.types import ObjectModel
from flose.errors import FloseInputError
from flose.io.files import atomic_write_bytes


def load_mesh(path: str | Path, obj_id: int = 0) -> ObjectModel:
    """Read a triangle mesh in mm, with vertex colours or a texture when present.

    Raises FloseInputError for a missing/unreadable file, a point cloud without faces, or non-finite vertices.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FloseInputError(path, "model file not found", "check the models/ folder and the obj_id (BOP names models obj_XXXXXX.ply)")
    try:
        mesh = trimesh.load(str(path), process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise FloseInputError(path, f"cannot read mesh ({type(exc).__name__}: {' '.join(str(exc).split())[:160]})",
                              "export it as PLY or OBJ") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(getattr(mesh, "faces", [])) == 0:
        raise FloseInputError(path, "mesh has no faces (a point cloud?)", "export a triangle mesh; rendering and VSD need faces")
    try:
        return _to_model(mesh, path, obj_id)
    except FloseInputError:
        raise
    except Exception as exc:  # a file trimesh read but whose arrays are inconsistent (corrupt counts, indices)
        raise FloseInputError(path, f"corrupt mesh ({type(exc).__name__}: {' '.join(str(exc).split())[:160]})",
                              "re-export it as PLY or OBJ") from None


def _to_model(mesh, path: Path, obj_id: int) -> ObjectModel:
    """A loaded trimesh -> ObjectModel (checked: finite vertices, face indices in range)."""
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise FloseInputError(path, f"mesh arrays have shapes {V.shape} and {F.shape}", "export a triangle mesh")
    if not np.isfinite(V).all():
        raise FloseInputError(path, "mesh has NaN/inf vertices", "clean the mesh")
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise FloseInputError(path, "mesh face indices out of range", "re-export the mesh")
    normals = None
    raw_normals = mesh.metadata.get("_ply_raw", {}).get("vertex", {}).get("data") if hasattr(mesh, "metadata") else None
    if raw_normals is not None:
        names = raw_normals.keys() if isinstance(raw_normals, dict) else (raw_normals.dtype.names or ())
        if all(k in names for k in ("nx", "ny", "nz")):
            normals = np.stack([np.asarray(raw_normals[k]).ravel() for k in ("nx", "ny", "nz")], 1).astype(np.float64)
            if normals.shape != V.shape:
                normals = None
    if normals is None:
        normals = np.asarray(mesh.vertex_normals, dtype=np.float64)
    colors = uv = texture = None
    vis = mesh.visual
    if getattr(vis, "kind", None) == "vertex":
        colors = np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8)
    elif getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
        uv = np.asarray(vis.uv, dtype=np.float64)
        img = getattr(vis.material, "image", None)
        if img is None and hasattr(vis.material, "baseColorTexture"):
            img = vis.material.baseColorTexture
        if img is not None:
            texture = np.asarray(img.convert("RGB"))
        else:
            uv = None
    return ObjectModel(obj_id=obj_id, vertices=V, faces=F, vertex_normals=normals, vertex_colors=colors,
                       uv=uv, texture=texture, path=str(path))


def save_ply(model: ObjectModel, path: str | Path) -> None:
    """Write ``model`` as a binary little-endian PLY (BOP style), atomically.

    Vertex properties: x y z (float, mm), nx ny nz (float, if normals), red green blue (uchar, if
    vertex colours), texture_u texture_v (float, if uv); faces: ``list uchar int vertex_indices``.
    The file is written to a temporary file in the same folder and moved into place with
    ``os.replace`` (parent folders are created).
    """
    V = np.asarray(model.vertices, dtype=np.float64)
    F = np.asarray(model.faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError("vertices must be (V, 3) and faces (F, 3)")
    if len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError("face indices out of range")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    cols = [V]
    if model.vertex_normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        cols.append(np.asarray(model.vertex_normals, dtype=np.float64).reshape(len(V), 3))
    ncol = None
    if model.vertex_colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        ncol = np.asarray(model.vertex_colors)[:, :3].reshape(len(V), 3)
    uv = None
    if model.uv is not None:
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
        uv = np.asarray(model.uv, dtype=np.float64).reshape(len(V), 2)
    vert = np.zeros(len(V), dtype=fields)
    names = [f[0] for f in fields]
    flat = np.concatenate(cols, axis=1)
    for k, nm in enumerate(names[: flat.shape[1]]):
        vert[nm] = flat[:, k]
    if ncol is not None:
        for k, nm in enumerate(("red", "green", "blue")):
            vert[nm] = np.clip(ncol[:, k], 0, 255).astype(np.uint8)
    if uv is not None:
        vert["texture_u"], vert["texture_v"] = uv[:, 0], uv[:, 1]
    face = np.zeros(len(F), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = F
    type_name = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment flose procedural model, units: mm",
              f"element vertex {len(V)}"]
    header += [f"property {type_name[t]} {nm}" for nm, t in fields]
    header += [f"element face {len(F)}", "property list uchar int vertex_indices", "end_header"]
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    atomic_write_bytes(path, data)


def write_points_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY of coloured points (mm), written atomically."""
    xyz = np.asarray(xyz, dtype="<f4").reshape(-1, 3)
    rgb = np.asarray(rgb, dtype=np.uint8).reshape(-1, 3)
    rec = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["r"], rec["g"], rec["b"] = rgb.T
    head = ("ply\nformat binary_little_endian 1.0\n"
            f"element vertex {len(rec)}\nproperty float x\nproperty float y\nproperty float z\n"
            "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n").encode()
    atomic_write_bytes(path, head + rec.tobytes())
