"""Benchmark of the appearance backends (Gamma): speed and discriminability.

For every backend: the time of one 224-px crop (``dense`` on a (1, 224, 224, 3) image; warm), the time
of the multi-view query features of one object, their coverage, and a discriminability measure on the
built-in coloured objects (``flose.synth.objects.builtin_objects``; a coloured cube if absent):

* render the object at random poses in a 640 x 480 camera over a textured support plane (the
  "target" view, another lighting than the query renderings);
* take the target features of random object pixels (:func:`target_features`) and, for each, the
  query point with the most similar feature (cosine), among all N query points;
* correct if that point is within 5 % / 10 % of the object diameter of the model point the pixel
  truly sees; also the median error (fraction of the diameter) and the cosine gap (mean cosine to the
  true point's feature minus mean cosine to random points' features).

Measured in two feature spaces: the backend's raw features and the PCA-64 projection fitted on the
query features of all evaluated objects (what the flow model sees).  Chance level (a uniformly random
query point) is reported too.  Run::

    python -m benchmarks.bench_appearance --out bench_appearance.json
    python -m benchmarks.bench_appearance --backends rgb xfeat dinov2-onnx dinov2:/w/dinov2-giant --objects 1 2 5
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np


def _objects(ids):
    try:
        from flose.synth.objects import builtin_objects

        objs = {m.obj_id: m for m, _ in builtin_objects()}
        return [objs[i] for i in ids if i in objs], "builtin_objects"
    except ImportError:
        return [_coloured_cube()], "coloured cube"


def _coloured_cube():
    import trimesh

    from flose.types import ObjectModel

    m = trimesh.creation.box(extents=(100.0, 100.0, 100.0))
    m = m.subdivide().subdivide().subdivide()
    V = np.asarray(m.vertices)
    F = np.asarray(m.faces)
    V2 = V[F].reshape(-1, 3)
    F2 = np.arange(len(V2)).reshape(-1, 3)
    n = np.asarray(m.face_normals)
    base = np.array([[230, 40, 40], [40, 200, 40], [40, 60, 230], [230, 220, 40], [220, 40, 220], [40, 220, 220]])
    ax = np.abs(n).argmax(1) * 2 + (n[np.arange(len(n)), np.abs(n).argmax(1)] < 0)
    c = np.repeat(base[ax], 3, axis=0).astype(np.float64)
    chk = ((np.floor(V2[:, 0] / 25) + np.floor(V2[:, 1] / 25) + np.floor(V2[:, 2] / 25)) % 2)[:, None]
    c = np.clip(c * (0.6 + 0.4 * chk), 0, 255).astype(np.uint8)
    return ObjectModel(obj_id=99, vertices=V2, faces=F2.astype(np.int64), vertex_colors=c)


def sample_surface(model, n, seed=0):
    import trimesh

    tm = trimesh.Trimesh(model.vertices, model.faces, process=False)
    pts, _ = trimesh.sample.sample_surface_even(tm, n, seed=seed)
    if len(pts) < n:
        extra, _ = trimesh.sample.sample_surface(tm, n - len(pts), seed=seed)
        pts = np.concatenate([pts, extra])
    return np.asarray(pts[:n], dtype=np.float64)


def _l2n(x):
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def target_views(model, renderer, n_views, n_pix, seed):
    """Rendered target views: [(rgb, mask, pixels (M,2), true model points (M,3)), ...]."""
    from flose.geometry.render import Light
    from flose.geometry.rigid import random_rotation

    rng = np.random.default_rng(seed)
    K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])
    V = model.vertices
    diam = float(np.linalg.norm(V.max(0) - V.min(0)))
    out = []
    for _ in range(n_views):
        R = random_rotation(rng)
        c = 0.5 * (V.min(0) + V.max(0))
        z = 4.0 * diam
        t = np.array([rng.uniform(-0.15, 0.15) * z * 0.5, rng.uniform(-0.1, 0.1) * z * 0.5, z]) - R @ c
        plane = (np.array([0.0, -0.3, -1.0]) / np.linalg.norm([0.0, -0.3, -1.0]), -(z + 0.6 * diam) / np.linalg.norm([0.0, -0.3, -1.0]),
                 np.array([0.55, 0.5, 0.42]))
        light = Light(direction=np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), 1.0]), intensity=0.75, ambient=0.35)
        r = renderer.render(K, 640, 480, [(model.obj_id, R, t)], shade=True, lights=[light], plane=plane)
        mask = r.inst == 0
        v, u = np.nonzero(mask)
        sel = rng.choice(len(u), size=min(n_pix, len(u)), replace=False)
        uv = np.stack([u[sel], v[sel]], 1)
        out.append((r.rgb, mask, uv, r.model_xyz[v[sel], u[sel]].astype(np.float64)))
    return out


def correspondence_metrics(tf, qf, points, true_xyz, diameter, rng):
    tn, qn = _l2n(tf.astype(np.float64)), _l2n(qf.astype(np.float64))
    cos = tn @ qn.T
    pred = cos.argmax(1)
    err = np.linalg.norm(points[pred] - true_xyz, axis=1) / diameter
    from scipy.spatial import cKDTree

    _, gt = cKDTree(points).query(true_xyz)
    rnd = rng.integers(0, len(points), len(tf))
    chance = np.linalg.norm(points[rnd] - true_xyz, axis=1) / diameter
    return {
        "acc@5%": float((err < 0.05).mean()),
        "acc@10%": float((err < 0.10).mean()),
        "median_err": float(np.median(err)),
        "cos_gap": float(cos[np.arange(len(tf)), gt].mean() - cos[np.arange(len(tf)), rnd].mean()),
        "chance_acc@10%": float((chance < 0.10).mean()),
    }


def real_targets(root):
    """The real BOP test images under ``shared/data/real`` (LM-O can, TYO-L basket): [(name, model, rgb, mask, K, R, t)]."""
    from pathlib import Path

    from flose.io.files import read_json, read_mask, read_rgb
    from flose.io.mesh import load_mesh

    out = []
    root = Path(root)
    for name in ("lmo", "tyol"):
        d = root / name
        if not d.is_dir():
            continue
        tgt = read_json(d / "test_targets_bop19.json")[0]
        sc = d / "test" / f"{tgt['scene_id']:06d}"
        im = str(tgt["im_id"])
        gt = read_json(sc / "scene_gt.json")[im][0]
        cam = read_json(sc / "scene_camera.json")[im]
        model = load_mesh(d / "models" / f"obj_{tgt['obj_id']:06d}.ply", tgt["obj_id"])
        rgb = read_rgb(sc / "rgb" / f"{tgt['im_id']:06d}.png")
        mask = read_mask(sc / "mask_visib" / f"{tgt['im_id']:06d}_000000.png")
        out.append((name, model, rgb, mask, np.array(cam["cam_K"]).reshape(3, 3),
                    np.array(gt["cam_R_m2c"]).reshape(3, 3), np.array(gt["cam_t_m2c"], dtype=float)))
    return out


def bench_real(backend, reals, args, settings):
    """Discriminability on real images: real target crop vs features of renderings of the real model."""
    from flose.features.appearance.pca import PCAProjector
    from flose.features.appearance.query import query_features
    from flose.features.appearance.target import target_features
    from flose.geometry.render import Renderer

    res = {}
    rng = np.random.default_rng(2)
    for name, model, rgb, mask, K, R, t in reals:
        renderer = Renderer([model])
        pts = sample_surface(model, args.points, seed=0)
        tq = time.perf_counter()
        q = query_features(backend, model, pts, settings=settings, renderer=renderer)
        tq = time.perf_counter() - tq
        H, W = mask.shape
        r = renderer.render(K, W, H, [(model.obj_id, R, t)])
        ok = mask & (r.inst == 0)
        v, u = np.nonzero(ok)
        sel = rng.choice(len(u), size=min(args.pixels, len(u)), replace=False)
        uv = np.stack([u[sel], v[sel]], 1)
        xyz = r.model_xyz[v[sel], u[sel]].astype(np.float64)
        diam = float(np.linalg.norm(model.vertices.max(0) - model.vertices.min(0)))
        pca = PCAProjector(64).fit(q.features)
        out = {"query_s": tq, "coverage": q.coverage, "mask_px": int(ok.sum())}
        for bg in args.backgrounds:
            tf = target_features(backend, rgb, ok, uv, background=bg)
            out[bg] = {"raw": correspondence_metrics(tf, q.features, pts, xyz, diam, rng),
                       "pca64": correspondence_metrics(pca.transform(tf), pca.transform(q.features), pts, xyz, diam, rng)}
        res[name] = out
    return res


def _mean_dicts(ds):
    return {k: float(np.mean([d[k] for d in ds])) for k in ds[0]}


def bench_backend(spec, objects, args):
    from flose.features.appearance.pca import PCAProjector
    from flose.features.appearance.query import ViewSettings, query_features
    from flose.features.appearance.registry import make_backend
    from flose.features.appearance.target import target_features
    from flose.geometry.render import Renderer

    t = time.perf_counter()
    backend = make_backend(spec, **({"input_size": args.input_size} if args.input_size else {}))
    build_s = time.perf_counter() - t
    img = np.random.default_rng(0).integers(0, 255, (1, backend.input_size, backend.input_size, 3), dtype=np.uint8)
    backend.dense(img)  # warm-up
    crop224 = make_backend(spec, input_size=224) if backend.input_size != 224 else backend
    img224 = img[:, :224, :224] if backend.input_size >= 224 else np.zeros((1, 224, 224, 3), np.uint8)
    crop224.dense(img224)
    reps = []
    for _ in range(args.reps):
        t = time.perf_counter()
        crop224.dense(img224)
        reps.append(time.perf_counter() - t)
    res = {"spec": spec, "name": backend.name, "G": backend.dim, "input_size": backend.input_size, "build_s": build_s,
           "dense_224_s": float(np.median(reps)), "objects": {}}
    renderer = Renderer(objects)
    settings = ViewSettings(n_views=args.views, image_size=args.image_size)
    per_obj = {}
    for m in objects:
        pts = sample_surface(m, args.points, seed=m.obj_id)
        t = time.perf_counter()
        q = query_features(backend, m, pts, settings=settings, renderer=renderer)
        qt = time.perf_counter() - t
        per_obj[m.obj_id] = (pts, q)
        res["objects"][m.obj_id] = {"query_s": qt, "coverage": q.coverage, "n_unseen": q.n_unseen}
    pca = PCAProjector(64).fit([q.features for _, q in per_obj.values()])
    rng = np.random.default_rng(1)
    for m in objects:
        pts, q = per_obj[m.obj_id]
        diam = float(np.linalg.norm(m.vertices.max(0) - m.vertices.min(0)))
        views = target_views(m, renderer, args.target_views, args.pixels, seed=100 + m.obj_id)
        out = {}
        t_target = []
        for bg in args.backgrounds:
            raw, prj = [], []
            for rgb, mask, uv, xyz in views:
                t = time.perf_counter()
                tf = target_features(backend, rgb, mask, uv, background=bg)
                t_target.append(time.perf_counter() - t)
                raw.append(correspondence_metrics(tf, q.features, pts, xyz, diam, rng))
                prj.append(correspondence_metrics(pca.transform(tf), pca.transform(q.features), pts, xyz, diam, rng))
            out[bg] = {"raw": _mean_dicts(raw), "pca64": _mean_dicts(prj)}
        res["objects"][m.obj_id].update({"diameter_mm": diam, "target_s": float(np.median(t_target)), **out})
    summary = {}
    for bg in args.backgrounds:
        for space in ("raw", "pca64"):
            summary[f"{bg}/{space}"] = _mean_dicts([res["objects"][m.obj_id][bg][space] for m in objects])
    res["summary"] = summary
    if args.real:
        res["real"] = bench_real(backend, args.real_sets, args, settings)
    res["query_s_mean"] = float(np.mean([res["objects"][m.obj_id]["query_s"] for m in objects]))
    return res


def time_random_dinov2(size, objects, args):
    """Timing only (random weights: discriminability meaningless): a DINOv2 of an official architecture."""
    import torch
    from transformers import Dinov2Config, Dinov2Model

    from flose.features.appearance.backends.dinov2 import ARCHS, Dinov2Backend
    from flose.features.appearance.query import ViewSettings, query_features

    from flose.geometry.render import Renderer

    torch.manual_seed(0)
    t = time.perf_counter()
    model = Dinov2Model(Dinov2Config(image_size=518, patch_size=14, **ARCHS[size])).eval()
    res = {"spec": f"dinov2:{size} (random weights, timing only)", "build_s": time.perf_counter() - t,
           "params_M": sum(p.numel() for p in model.parameters()) / 1e6}
    for S in (224, 448):
        b = Dinov2Backend(size, input_size=S, model=model, device=args.device)
        img = np.random.default_rng(0).integers(0, 255, (1, S, S, 3), dtype=np.uint8)
        b.dense(img)
        reps = []
        for _ in range(max(1, min(args.reps, 3))):
            t = time.perf_counter()
            b.dense(img)
            reps.append(time.perf_counter() - t)
        res[f"dense_{S}_s"] = float(np.median(reps))
        m = objects[0]
        pts = sample_surface(m, args.points, seed=m.obj_id)
        t = time.perf_counter()
        query_features(b, m, pts, settings=ViewSettings(n_views=args.time_views, image_size=S), renderer=Renderer([m]))
        dt = time.perf_counter() - t
        res[f"query_{S}_s_{args.time_views}views"] = dt
        res[f"query_{S}_s_est_{args.views}views"] = dt * args.views / args.time_views
        res["G"] = b.dim
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backends", nargs="+", default=["rgb", "xfeat", "dinov2-onnx"])
    ap.add_argument("--objects", nargs="+", type=int, default=[1, 2, 5, 7], help="built-in object ids")
    ap.add_argument("--views", type=int, default=32, help="query views")
    ap.add_argument("--image-size", type=int, default=None, help="query rendering side (default: backend input size)")
    ap.add_argument("--input-size", type=int, default=None, help="override every backend's input size")
    ap.add_argument("--points", type=int, default=2048, help="query points per object")
    ap.add_argument("--target-views", type=int, default=4)
    ap.add_argument("--pixels", type=int, default=600, help="target pixels per view")
    ap.add_argument("--backgrounds", nargs="+", default=["keep", "black"])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--time-dinov2", nargs="*", default=[], choices=["small", "base", "large", "giant"],
                    help="also time randomly initialised DINOv2 models of these official sizes (no weights needed)")
    ap.add_argument("--time-views", type=int, default=4, help="views of the --time-dinov2 query timing (scaled to --views)")
    ap.add_argument("--device", default=None, help="torch device for --time-dinov2 (default cuda if available)")
    ap.add_argument("--real", default=None,
                    help="folder with the real test sets lmo/ and tyol/ (default: ../shared/data/real beside the repo, "
                         "if present; 'none' to skip).  TEST data: use to check, not to tune")
    ap.add_argument("--out", default=None, help="write JSON here")
    args = ap.parse_args(argv)

    import torch
    from pathlib import Path

    if args.real is None:
        cand = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
        args.real = str(cand) if cand.is_dir() else "none"
    args.real_sets = real_targets(args.real) if args.real != "none" else []
    if not args.real_sets:
        args.real = None
    objects, source = _objects(args.objects)
    report = {"machine": {"python": sys.version.split()[0], "platform": platform.platform(), "torch": torch.__version__,
                          "threads": torch.get_num_threads()},
              "objects_source": source, "object_ids": [m.obj_id for m in objects], "args": {k: v for k, v in vars(args).items() if k != "real_sets"}, "backends": {}}
    for spec in args.backends:
        try:
            r = bench_backend(spec, objects, args)
        except Exception as exc:  # a missing optional package must not stop the others
            r = {"spec": spec, "error": f"{type(exc).__name__}: {exc}"}
        report["backends"][spec] = r
        if "error" in r:
            print(f"{spec}: ERROR {r['error']}", flush=True)
            continue
        s = r["summary"]
        print(f"{spec}: G={r['G']} in={r['input_size']} dense224={r['dense_224_s'] * 1e3:.0f} ms "
              f"query={r['query_s_mean']:.1f} s/object", flush=True)
        rows = list(s.items())
        for name, rr in r.get("real", {}).items():
            rows += [(f"REAL {name} {bg}/{sp}", rr[bg][sp]) for bg in args.backgrounds for sp in ("raw", "pca64")]
        for k, v in rows:
            print(f"    {k:22s} acc@5%={v['acc@5%']:.3f} acc@10%={v['acc@10%']:.3f} med_err={v['median_err']:.3f} "
                  f"cos_gap={v['cos_gap']:.3f} (chance acc@10%={v['chance_acc@10%']:.3f})", flush=True)
    for size in args.time_dinov2:
        try:
            r = time_random_dinov2(size, objects, args)
        except Exception as exc:
            r = {"spec": f"dinov2:{size}", "error": f"{type(exc).__name__}: {exc}"}
        report["backends"][f"dinov2:{size}:random"] = r
        print(f"dinov2:{size} (random weights): " + ", ".join(f"{k}={v:.2f}" for k, v in r.items() if isinstance(v, float)),
              flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    return report


if __name__ == "__main__":
    main()
