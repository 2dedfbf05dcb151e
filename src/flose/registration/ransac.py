"""Batched correspondence RANSAC in torch: all hypotheses at once, several objects at once.

For correspondences ``T[i] <-> T_hat[i]`` (any length unit, see :mod:`flose.registration.types`):

1. every minimal sample (3 distinct correspondences) is drawn up front from one seeded generator;
   the same uniform numbers are shared by all objects of a batch and mapped to each object's own N,
   so an object gets exactly the samples it would get alone (batched == per-object results);
2. samples whose source or destination triangle is degenerate (coincident or collinear points) are
   discarded; the others get a Kabsch fit in one batched 3x3 SVD, with the determinant correction
   (never a reflection);
3. all hypotheses are scored in one batched GEMM: with centred points ``p`` (target) and ``q`` (T_hat),
   ``|R p + t - q|^2 - thr^2 = [q(x)p, p, q, |p|^2+|q|^2, 1] . [-2 vec R, 2 R^T t, -2 t, 1, |t|^2 - thr^2]``,
   so one (H x 17) @ (17 x N) product per object gives every squared residual minus the threshold; the
   inlier count is the number of negative entries (float32; memory bounded by ``chunk_elements``);
4. most inliers wins (the first hypothesis among equals); optional early stop at a confidence like
   Open3D's (``k >= log(1-c) / log(1-w^3)``, ``w`` the best inlier ratio so far): the first 64 samples are
   scored, then the samples up to the current estimate of ``k`` (at least 64 more), and so on;
5. the winner is refitted by Kabsch on its inliers (float64), ``refit_iterations`` times.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from flose.registration.types import SolverParams

#: first chunk of the early-stop schedule (the next chunk ends where the confidence test would stop)
FIRST_CHUNK = 64
_PAD = 1e30  # squared-residual offset of padding rows: never an inlier


@dataclass
class RansacOutput:
    """RANSAC result for one object. R (3,3), t (3,): target -> model (``T_hat ~ R T + t``), input units.

    inliers: (N,) bool at the final (refitted) pose; n_inliers its count; hypothesis_inliers: inliers of the
    winning minimal-sample hypothesis; iterations: minimal samples drawn (Open3D's iteration count);
    scored: hypotheses that passed the degeneracy test and the sample check and were scored;
    ok/message: failure flag and reason.
    seconds: {"ransac": sampling + fitting + scoring, "refit": final Kabsch refits} (a batch's time is
    shared equally by its objects).
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    n_inliers: int
    hypothesis_inliers: int
    iterations: int
    scored: int = 0
    ok: bool = True
    message: str = ""
    seconds: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _as_tensor(x, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(device=device, dtype=torch.float64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64), device=device)


def _pick_device(pairs, params: SolverParams) -> torch.device:
    if params.device is not None:
        return torch.device(params.device)
    for T, That in pairs:
        for x in (T, That):
            if isinstance(x, torch.Tensor):
                return x.device
    return torch.device("cpu")


def kabsch_batched(P: torch.Tensor, Qp: torch.Tensor, w: torch.Tensor | None = None):
    """Batched weighted Kabsch: ``Qp ~ R P + t``. P, Qp (..., K, 3); w (..., K) or None.

    Returns R (..., 3, 3) with det = +1 and t (..., 3). Rank-deficient inputs (fewer than 3 independent
    points) give *a* rotation; callers screen degenerate samples themselves.
    """
    if w is None:
        w = torch.ones(P.shape[:-1], dtype=P.dtype, device=P.device)
    sw = w.sum(-1, keepdim=True).clamp_min(1e-300)
    cp = (w[..., None] * P).sum(-2) / sw
    cq = (w[..., None] * Qp).sum(-2) / sw
    H = torch.einsum("...ki,...kj->...ij", (P - cp[..., None, :]) * w[..., None], Qp - cq[..., None, :])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.where(torch.linalg.det(U) * torch.linalg.det(Vh) < 0, -1.0, 1.0).to(P.dtype)
    D = torch.ones(H.shape[:-1], dtype=P.dtype, device=P.device)
    D[..., 2] = d
    R = Vh.transpose(-1, -2) @ (D[..., None] * U.transpose(-1, -2))
    t = cq - (R @ cp[..., None])[..., 0]
    return R, t


def _sample_indices(u: torch.Tensor, N: torch.Tensor) -> torch.Tensor:
    """Uniform numbers u (H,3) in [0,1) and sizes N (B,) >= 3 -> distinct index triples (B,H,3)."""
    Nf = N.to(torch.float64)[:, None]
    Nl = N[:, None]
    i0 = torch.minimum(torch.floor(u[None, :, 0] * Nf).long(), Nl - 1)
    i1 = torch.minimum(torch.floor(u[None, :, 1] * (Nf - 1)).long(), Nl - 2)
    i1 = i1 + (i1 >= i0).long()
    lo, hi = torch.minimum(i0, i1), torch.maximum(i0, i1)
    i2 = torch.minimum(torch.floor(u[None, :, 2] * (Nf - 2)).long(), Nl - 3)
    i2 = i2 + (i2 >= lo).long()
    i2 = i2 + (i2 >= hi).long()
    return torch.stack([i0, i1, i2], -1)


def _non_degenerate(tri: torch.Tensor, tol: float) -> torch.Tensor:
    """tri (..., 3, 3) triangles (three points) -> (...) True where not collinear / coincident."""
    e1 = tri[..., 1, :] - tri[..., 0, :]
    e2 = tri[..., 2, :] - tri[..., 0, :]
    e3 = tri[..., 2, :] - tri[..., 1, :]
    area2 = torch.linalg.vector_norm(torch.cross(e1, e2, dim=-1), dim=-1)
    longest2 = torch.stack([(e1 * e1).sum(-1), (e2 * e2).sum(-1), (e3 * e3).sum(-1)], -1).amax(-1)
    return (longest2 > 0) & (area2 > tol * longest2)


def _plane_frame(p: torch.Tensor, tol: float):
    """Centred triangles p (..., 3, 3) -> orthonormal frame (..., 3, 3) (rows a1, a2, a3 = normal) and a
    non-degeneracy mask (``2 * area > tol * longest_edge^2``)."""
    e1 = p[..., 1, :] - p[..., 0, :]
    e2 = p[..., 2, :] - p[..., 0, :]
    e3 = p[..., 2, :] - p[..., 1, :]
    n = torch.cross(e1, e2, dim=-1)
    area2 = torch.linalg.vector_norm(n, dim=-1)
    l1 = (e1 * e1).sum(-1)
    longest2 = torch.maximum(torch.maximum(l1, (e2 * e2).sum(-1)), (e3 * e3).sum(-1))
    ok = (longest2 > 0) & (area2 > tol * longest2)
    a1 = e1 / l1.sqrt().clamp_min(1e-300)[..., None]
    a3 = n / area2.clamp_min(1e-300)[..., None]
    a2 = torch.cross(a3, a1, dim=-1)
    return torch.stack([a1, a2, a3], -2), ok


def kabsch_triplets(src: torch.Tensor, dst: torch.Tensor, tol: float = 1e-3):
    """Exact least-squares rigid fit of 3-point samples in closed form: ``dst ~ R src + t``.

    src, dst (..., 3, 3) (three points each). For 3 points the Kabsch problem reduces to a 2D orthogonal
    Procrustes problem between the two triangle planes (the optimal rotation maps the source plane onto
    the destination plane; in-plane it is the orthogonal polar factor of the 2x2 cross-covariance, a
    rotation or a reflection; a reflection is completed by flipping the normal, so ``det R = +1``).
    This gives the same R as the SVD Kabsch with the determinant correction (:func:`kabsch_batched`),
    without a batched 3x3 SVD. Returns R (..., 3, 3), t (..., 3) and ``ok`` (...): False for degenerate
    samples (coincident or collinear points in either set; their R, t are meaningless).
    """
    cs = src.mean(-2, keepdim=True)
    cd = dst.mean(-2, keepdim=True)
    p, q = src - cs, dst - cd
    A, ok_a = _plane_frame(p, tol)
    Bf, ok_b = _plane_frame(q, tol)
    pa = p @ A[..., :2, :].transpose(-1, -2)  # (..., 3, 2) in-plane coordinates
    qb = q @ Bf[..., :2, :].transpose(-1, -2)
    G = qb.transpose(-1, -2) @ pa  # (..., 2, 2) = sum_k q_k p_k^T
    g11, g12, g21, g22 = G[..., 0, 0], G[..., 0, 1], G[..., 1, 0], G[..., 1, 1]
    rr = torch.hypot(g11 + g22, g21 - g12)
    rf = torch.hypot(g11 - g22, g12 + g21)
    rot = rr >= rf
    c = torch.where(rot, (g11 + g22) / rr.clamp_min(1e-300), (g11 - g22) / rf.clamp_min(1e-300))
    s = torch.where(rot, (g21 - g12) / rr.clamp_min(1e-300), (g12 + g21) / rf.clamp_min(1e-300))
    sg = torch.where(rot, 1.0, -1.0).to(src.dtype)
    zero = torch.zeros_like(c)
    M = torch.stack([torch.stack([c, -sg * s, zero], -1), torch.stack([s, sg * c, zero], -1),
                     torch.stack([zero, zero, sg], -1)], -2)  # (..., 3, 3) in the frames
    R = Bf.transpose(-1, -2) @ M @ A
    t = cd[..., 0, :] - (R @ cs[..., 0, :, None])[..., 0]
    return R, t, ok_a & ok_b


def _required_iterations(best: torch.Tensor, N: torch.Tensor, confidence: float) -> torch.Tensor:
    """Open3D's stopping number ``log(1-c) / log(1 - w^3)`` (inf when no inlier yet, 0 when w = 1)."""
    w = (best.clamp_min(0).to(torch.float64) / N.to(torch.float64)).clamp(0.0, 1.0)
    p = w ** 3
    k = torch.full_like(w, math.inf)
    good = p > 0
    k[good] = math.log(1.0 - confidence) / torch.log1p(-p[good].clamp_max(1.0 - 1e-16))
    k[p >= 1.0] = 0.0
    return torch.ceil(k)


@contextlib.contextmanager
def torch_threads(n: int | None, device: torch.device):
    """Temporarily run torch's CPU ops on ``n`` threads (None or a non-CPU device: unchanged)."""
    if n is None or device.type != "cpu" or torch.get_num_threads() == n:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def ransac_batch(pairs: Sequence, thresholds, params: SolverParams = SolverParams()) -> list[RansacOutput]:
    """Correspondence RANSAC for several objects at once (different sizes -> one padded batch).

    pairs: sequence of ``(T (N_b,3), T_hat (N_b,3))`` numpy arrays or torch tensors (one pair per object).
    thresholds: the inlier threshold(s) in input units, one float or one per object.
    Returns one :class:`RansacOutput` per object, each equal to what that object would get alone
    (same seed, same samples, same scores).
    """
    pairs = list(pairs)
    with torch_threads(params.threads, _pick_device(pairs, params) if pairs else torch.device("cpu")):
        return _ransac_batch(pairs, thresholds, params)


def _ransac_batch(pairs: list, thresholds, params: SolverParams) -> list[RansacOutput]:
    t_start = time.perf_counter()
    pairs = list(pairs)
    B_all = len(pairs)
    if B_all == 0:
        return []
    thr_all = np.broadcast_to(np.asarray(thresholds, dtype=np.float64), (B_all,)).copy()
    device = _pick_device(pairs, params)
    outs: list[RansacOutput | None] = [None] * B_all
    sizes = []
    for b, (T, That) in enumerate(pairs):
        if tuple(T.shape[1:]) != (3,) or tuple(That.shape) != tuple(T.shape):
            raise ValueError(f"object {b}: T {tuple(T.shape)} and T_hat {tuple(That.shape)} must both be (N, 3)")
        sizes.append(int(T.shape[0]))
    work = [b for b in range(B_all) if sizes[b] >= 3]
    for b in range(B_all):
        if sizes[b] < 3:
            outs[b] = _failure(pairs[b], f"need >= 3 correspondences, got {sizes[b]}")
    if not work:
        return outs
    B = len(work)
    N = torch.tensor([sizes[b] for b in work], dtype=torch.long, device=device)
    Nmax = int(N.max())
    P = torch.zeros(B, Nmax, 3, dtype=torch.float64, device=device)
    Qh = torch.zeros_like(P)
    for k, b in enumerate(work):
        P[k, : sizes[b]] = _as_tensor(pairs[b][0], device)
        Qh[k, : sizes[b]] = _as_tensor(pairs[b][1], device)
    if not (torch.isfinite(P).all() and torch.isfinite(Qh).all()):
        bad = [b for k, b in enumerate(work) if not (torch.isfinite(P[k]).all() and torch.isfinite(Qh[k]).all())]
        raise ValueError(f"objects {bad}: T / T_hat contain NaN or inf")
    mask = torch.arange(Nmax, device=device)[None] < N[:, None]
    mf = mask.to(torch.float64)
    cP = (P * mf[..., None]).sum(1) / N[:, None]
    cQ = (Qh * mf[..., None]).sum(1) / N[:, None]
    Pc = (P - cP[:, None]) * mf[..., None]
    Qc = (Qh - cQ[:, None]) * mf[..., None]
    thr2 = torch.as_tensor(thr_all[work] ** 2, dtype=torch.float64, device=device)

    # per-point features of the scoring GEMM (float32, centred coordinates)
    F = torch.cat([(Qc[..., :, None] * Pc[..., None, :]).reshape(B, Nmax, 9), Pc, Qc,
                   (Pc * Pc).sum(-1, keepdim=True) + (Qc * Qc).sum(-1, keepdim=True),
                   torch.ones(B, Nmax, 1, dtype=torch.float64, device=device)], -1)
    F[~mask] = 0.0
    F[..., 15][~mask] = _PAD
    Ft = F.to(torch.float32).transpose(1, 2).contiguous()  # (B, 17, Nmax)

    H = int(params.ransac_iterations)
    gen = torch.Generator(device="cpu").manual_seed(int(params.seed))
    u = torch.rand(H, 3, generator=gen, dtype=torch.float64).to(device)
    idx = _sample_indices(u, N)  # (B, H, 3)

    best = torch.full((B,), -1, dtype=torch.long, device=device)
    best_R = torch.eye(3, dtype=torch.float64, device=device).repeat(B, 1, 1)
    best_t = torch.zeros(B, 3, dtype=torch.float64, device=device)
    drawn = torch.zeros(B, dtype=torch.long, device=device)
    scored = torch.zeros(B, dtype=torch.long, device=device)
    active = torch.ones(B, dtype=torch.bool, device=device)
    early = params.confidence is not None
    bidx = torch.arange(B, device=device)
    # each object scores its hypotheses [drawn_b, end_b); with early stop the first chunk is FIRST_CHUNK and the
    # next one ends at the number of samples the current best requires (at least FIRST_CHUNK more)
    end = torch.full((B,), min(H, FIRST_CHUNK) if early else H, dtype=torch.long, device=device)
    hrange = torch.arange(H, device=device)
    while True:
        act = torch.nonzero(active)[:, 0]
        if len(act) == 0:
            break
        h0, h1 = int(drawn[act].min()), int(end[act].max())
        na = len(act)
        sub = idx[act, h0:h1]  # (na, hc, 3)
        ar = bidx[:na, None, None]
        src = Pc[act][ar, sub]  # (na, hc, 3, 3)
        dst = Qc[act][ar, sub]
        if params.minimal_solver == "svd":
            valid = _non_degenerate(src, params.degenerate_tol) & _non_degenerate(dst, params.degenerate_tol)
            R, t = kabsch_batched(src, dst)
        else:
            R, t, valid = kabsch_triplets(src, dst, params.degenerate_tol)
        if params.sample_check:  # the hypothesis must explain its own three correspondences
            r = src @ R.transpose(-1, -2) + t[..., None, :] - dst
            valid &= ((r * r).sum(-1) < thr2[act, None, None]).all(-1)
        hh = hrange[None, h0:h1]
        valid &= (hh >= drawn[act, None]) & (hh < end[act, None])  # this object's own range
        drawn[act] = end[act]
        nv = valid.sum(1)
        scored[act] += nv
        K = int(nv.max())
        if K > 0:
            # compact: the valid hypotheses of each object first (stable, so "first maximum" keeps its meaning)
            order = torch.sort((~valid).to(torch.uint8), dim=1, stable=True).indices[:, :K]  # (na, K)
            vk = valid.gather(1, order)
            Rk = R[ar[..., 0], order]  # (na, K, 3, 3)
            tk = t[ar[..., 0], order]
            W = torch.cat([-2.0 * Rk.reshape(na, K, 9), 2.0 * (Rk.transpose(-1, -2) @ tk[..., None])[..., 0],
                           -2.0 * tk, torch.ones(na, K, 1, dtype=torch.float64, device=device),
                           (tk * tk).sum(-1, keepdim=True) - thr2[act, None, None]], -1).to(torch.float32)
            counts = torch.empty(na, K, dtype=torch.long, device=device)
            Fa = Ft[act]
            step = max(1, int(params.chunk_elements) // max(1, na * Nmax))
            for s0 in range(0, K, step):
                D = torch.bmm(W[:, s0:s0 + step], Fa)  # (na, step, Nmax) = residual^2 - thr^2
                counts[:, s0:s0 + step] = D.lt_(0.0).sum(-1).round().long()
            counts[~vk] = -1
            carg = torch.argmax(counts, -1)  # first maximal hypothesis of the chunk
            ia = torch.arange(na, device=device)
            cmax = counts[ia, carg]
            better = cmax > best[act]
            upd = act[better]
            best[upd] = cmax[better]
            best_R[upd] = Rk[ia[better], carg[better]]
            best_t[upd] = tk[ia[better], carg[better]]
        if early:
            need = _required_iterations(best[act], N[act], float(params.confidence))
            d_act = drawn[act]
            stop = (need <= d_act) | (d_act >= H)
            active[act[stop]] = False
            nxt = torch.maximum(d_act + FIRST_CHUNK, need.clamp_max(H).long())
            end[act] = torch.minimum(nxt, torch.full_like(nxt, H))
        else:
            active[act] = False
    t_ransac = time.perf_counter() - t_start

    # final Kabsch refit(s) on the inliers of the winner, float64
    t1 = time.perf_counter()
    R, t = best_R.clone(), best_t.clone()
    found = best >= 3
    inl = _inliers(Pc, Qc, R, t, thr2, mask)
    for _ in range(max(0, int(params.refit_iterations))):
        enough = found & (inl.sum(1) >= 3)
        if not enough.any():
            break
        R2, t2 = kabsch_batched(Pc, Qc, inl.to(torch.float64))
        R = torch.where(enough[:, None, None], R2, R)
        t = torch.where(enough[:, None], t2, t)
        new = _inliers(Pc, Qc, R, t, thr2, mask)
        same = bool((new == inl).all())
        inl = new
        if same:
            break
    t_refit = time.perf_counter() - t1
    R_out = R
    t_out = cQ + t - (R @ cP[..., None])[..., 0]
    sec = {"ransac": t_ransac / B, "refit": t_refit / B}
    R_np, t_np, inl_np = R_out.cpu().numpy(), t_out.cpu().numpy(), inl.cpu().numpy()
    best_np, drawn_np, scored_np = best.cpu().numpy(), drawn.cpu().numpy(), scored.cpu().numpy()
    for k, b in enumerate(work):
        n = sizes[b]
        if best_np[k] < 3:
            outs[b] = _failure(pairs[b], "every minimal sample was degenerate (coincident or collinear points)"
                               if best_np[k] < 0 else "no hypothesis with >= 3 inliers", iterations=int(drawn_np[k]),
                               scored=int(scored_np[k]), seconds=sec)
            continue
        outs[b] = RansacOutput(R=R_np[k].copy(), t=t_np[k].copy(), inliers=inl_np[k, :n].copy(),
                               n_inliers=int(inl_np[k, :n].sum()), hypothesis_inliers=int(best_np[k]),
                               iterations=int(drawn_np[k]), scored=int(scored_np[k]), seconds=dict(sec))
    return outs


def _inliers(Pc, Qc, R, t, thr2, mask):
    r = Pc @ R.transpose(-1, -2) + t[:, None] - Qc
    return ((r * r).sum(-1) < thr2[:, None]) & mask


def _failure(pair, message: str, iterations: int = 0, scored: int = 0, seconds: dict | None = None) -> RansacOutput:
    T, That = pair
    T = T.detach().cpu().numpy() if isinstance(T, torch.Tensor) else np.asarray(T, dtype=np.float64)
    That = That.detach().cpu().numpy() if isinstance(That, torch.Tensor) else np.asarray(That, dtype=np.float64)
    n = len(T)
    t = (That.mean(0) - T.mean(0)) if n else np.zeros(3)
    return RansacOutput(R=np.eye(3), t=np.asarray(t, dtype=np.float64), inliers=np.zeros(n, dtype=bool), n_inliers=0,
                        hypothesis_inliers=0, iterations=iterations, scored=scored, ok=False, message=message,
                        seconds=dict(seconds or {"ransac": 0.0, "refit": 0.0}))


def ransac(T, T_hat, threshold: float, params: SolverParams = SolverParams()) -> RansacOutput:
    """Correspondence RANSAC for one object (see :func:`ransac_batch`)."""
    return ransac_batch([(T, T_hat)], threshold, params)[0]
