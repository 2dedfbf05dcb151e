"""A synthetic overlap task for the encoder Phi (tests, benchmarks, smoke runs): random box-with-bump objects.

:func:`make_toy_overlap_batch` builds batches in the layout :class:`flose.features.overlap.OverlapEncoder`
takes, labelled by :func:`overlap_labels`. These labels are the toy task's own (exact nearest distances
between the two sampled clouds); the labels training uses are computed by :func:`flose.samples.make_sample`.
"""

from __future__ import annotations

import math
from typing import Literal

import torch

__all__ = ["overlap_labels", "make_toy_overlap_batch", "flat_clouds", "encoder_inputs"]


@torch.no_grad()
def _nearest_distances(a: torch.Tensor, b: torch.Tensor, chunk: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance from every point of a (..., N, 3) to b (..., M, 3) and back, by chunked cdist."""
    d_a = []
    d_b = torch.full(b.shape[:-1], float("inf"), device=b.device, dtype=torch.float32)
    for i in range(0, a.shape[-2], chunk):
        d = torch.cdist(a[..., i : i + chunk, :].float(), b.float(), compute_mode="donot_use_mm_for_euclid_dist")
        d_a.append(d.min(dim=-1).values)
        d_b = torch.minimum(d_b, d.min(dim=-2).values)
    return torch.cat(d_a, dim=-1), d_b


@torch.no_grad()
def overlap_labels(
    q: torch.Tensor, t_r: torch.Tensor, eps: float, *, method: Literal["cdist", "kdtree"] = "cdist", chunk: int = 2048
) -> tuple[torch.Tensor, torch.Tensor]:
    """Overlap labels: ``y_q[i] = 1`` iff some point of ``t_r`` lies within ``eps`` of ``q[i]`` (<=), and
    ``y_t[j] = 1`` iff some point of ``q`` lies within ``eps`` of ``t_r[j]``.

    ``q`` (N, 3) and ``t_r`` (M, 3) must be in the same (model) frame -- T moved by the ground-truth pose --
    and the same units as ``eps`` (normalised: eps = 0.01 is 1 % of the diameter). Leading batch dims are
    allowed for ``method="cdist"`` (exact, chunked over q to bound memory). ``method="kdtree"`` uses scipy's
    cKDTree (CPU, unbatched; the tests check that it agrees with cdist). Returns float32 tensors in {0, 1}.
    """
    if q.shape[-1] != 3 or t_r.shape[-1] != 3:
        raise ValueError("points must be (..., 3)")
    if method == "kdtree":
        if q.ndim != 2 or t_r.ndim != 2:
            raise ValueError("kdtree labels take unbatched (N, 3) clouds")
        from scipy.spatial import cKDTree  # scipy: only for the kd-tree method

        qn, tn = q.detach().cpu().double().numpy(), t_r.detach().cpu().double().numpy()
        d_q = torch.from_numpy(cKDTree(tn).query(qn, k=1)[0])
        d_t = torch.from_numpy(cKDTree(qn).query(tn, k=1)[0])
        return (d_q <= eps).float().to(q.device), (d_t <= eps).float().to(q.device)
    if method != "cdist":
        raise ValueError(f"unknown method {method!r}")
    d_q, d_t = _nearest_distances(q, t_r, chunk)
    return (d_q <= eps).float(), (d_t <= eps).float()


def _box_surface(lo: torch.Tensor, hi: torch.Tensor, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """n points uniformly on the surface of the axis-aligned box [lo, hi], with outward normals."""
    size = hi - lo
    areas = torch.stack([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat_interleave(2)
    face = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=g)
    u = torch.rand(n, 3, generator=g)
    p = lo + u * size
    axis = face // 2
    upper = (face % 2).bool()
    p[torch.arange(n), axis] = torch.where(upper, hi[axis], lo[axis])
    nrm = torch.zeros(n, 3)
    nrm[torch.arange(n), axis] = torch.where(upper, 1.0, -1.0)
    return p, nrm


def _random_rotation(g: torch.Generator, max_angle_deg: float = 180.0) -> torch.Tensor:
    """Uniform (Haar) rotation for max_angle >= 180 deg, else a random axis and an angle ~ U(0, max).

    The quaternion -> matrix formula is that of :func:`flose.geometry.rigid.random_rotation` (numpy); this
    torch version draws from the toy task's ``torch.Generator``, so one seed fixes the whole batch.
    """
    if max_angle_deg >= 180.0:
        q = torch.randn(4, generator=g)
        q = q / q.norm()
    else:
        axis = torch.randn(3, generator=g)
        axis = axis / axis.norm()
        half = 0.5 * math.radians(max_angle_deg) * torch.rand(1, generator=g)
        q = torch.cat([torch.cos(half), torch.sin(half) * axis])
    w, x, y, z = q.tolist()
    return torch.tensor(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _toy_object(g: torch.Generator, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense surface samples of a random asymmetric object: a box with a smaller box ("bump") on a face."""
    half = 0.2 + 0.3 * torch.rand(3, generator=g)
    bump = 0.06 + 0.1 * torch.rand(3, generator=g)
    axis = int(torch.randint(3, (1,), generator=g))
    sign = 1.0 if torch.rand(1, generator=g).item() < 0.5 else -1.0
    centre = (torch.rand(3, generator=g) * 2 - 1) * (half - bump).clamp(min=0)
    centre[axis] = sign * (half[axis] + bump[axis] * 0.999)
    boxes = [(-half, half), (centre - bump, centre + bump)]
    pts, nrms = [], []
    for i, (lo, hi) in enumerate(boxes):
        p, nr = _box_surface(lo, hi, n, g)
        olo, ohi = boxes[1 - i]
        inside = ((p > olo + 1e-6) & (p < ohi - 1e-6)).all(-1)
        pts.append(p[~inside])
        nrms.append(nr[~inside])
    return torch.cat(pts), torch.cat(nrms)


@torch.no_grad()
def make_toy_overlap_batch(
    batch: int,
    n: int,
    *,
    eps: float = 0.05,
    visible: tuple[float, float] = (0.3, 0.7),
    noise: float = 0.005,
    max_angle: float = 180.0,
    axis_cuts: bool = False,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """Toy overlap task: Q = n points on a random asymmetric box-with-bump surface (normalised: centred,
    diameter 1), T = n points of a random half-space cut of it (visible fraction in ``visible``), noised
    (Gaussian, ``noise``), randomly rotated (uniformly on SO(3) for ``max_angle >= 180``, else by an angle up
    to ``max_angle`` degrees about a random axis) and re-centred on its own centroid; labels by
    :func:`overlap_labels` with ``eps``. The cut normal is uniform on the sphere, or with ``axis_cuts`` a
    random signed model axis jittered by 0.3 N(0, I) (an easier task: "which side is seen, how much").

    Returns (B, n, 3) ``q_xyz, q_nrm, t_xyz, t_nrm, t_r`` and (B, n) ``y_q, y_t``.
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    out = {k: [] for k in ("q_xyz", "q_nrm", "t_xyz", "t_nrm", "t_r", "y_q", "y_t")}
    for _ in range(batch):
        pool, pool_n = _toy_object(g, 12 * n)
        centre = (pool.min(0).values + pool.max(0).values) / 2
        diam = torch.cdist(pool[::8], pool[::8]).max()
        pool = (pool - centre) / diam
        qi = torch.randperm(pool.shape[0], generator=g)[:n]
        q, qn = pool[qi], pool_n[qi]
        d = torch.randn(3, generator=g)
        if axis_cuts:  # cut normal = a random signed model axis, jittered
            k = int(torch.randint(6, (1,), generator=g))
            d = 0.3 * d
            d[k // 2] += 1.0 if k % 2 else -1.0
        d = d / d.norm()
        frac = visible[0] + (visible[1] - visible[0]) * torch.rand(1, generator=g).item()
        proj = pool @ d
        vis = torch.nonzero(proj >= torch.quantile(proj, 1.0 - frac)).squeeze(1)
        ti = vis[torch.randint(vis.numel(), (n,), generator=g)] if vis.numel() < n else vis[torch.randperm(vis.numel(), generator=g)[:n]]
        t_r = pool[ti] + noise * torch.randn(n, 3, generator=g)
        tn = pool_n[ti]
        rot = _random_rotation(g, max_angle)
        t_cam = t_r @ rot.T
        t_cam = t_cam - t_cam.mean(0)
        y_q, y_t = overlap_labels(q, t_r, eps)
        for k, v in zip(out, (q, qn, t_cam, tn @ rot.T, t_r, y_q, y_t)):
            out[k].append(v)
    return {k: torch.stack(v) for k, v in out.items()}


def flat_clouds(batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """The encoder's flat point list of a batch: ``(xyz, nrm, cloud, num_clouds)``, cloud ids 2 b (Q) / 2 b + 1 (T)."""
    b, n = batch["q_xyz"].shape[:2]
    xyz = torch.cat([batch["q_xyz"], batch["t_xyz"]], 1).reshape(-1, 3)
    nrm = torch.cat([batch["q_nrm"], batch["t_nrm"]], 1).reshape(-1, 3)
    cloud = (2 * torch.arange(b)[:, None] + (torch.arange(2 * n) >= n)[None]).reshape(-1)
    return xyz, nrm, cloud, 2 * b


def encoder_inputs(batch: dict):
    """``(q_xyz, q_nrm, t_xyz, t_nrm)``, the positional arguments of the encoder."""
    return batch["q_xyz"], batch["q_nrm"], batch["t_xyz"], batch["t_nrm"]
