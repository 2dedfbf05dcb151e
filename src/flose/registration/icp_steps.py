"""The per-iteration updates of :mod:`flose.registration.icp`, batched over problems, and the pose gap its
``icp_merge`` compares problems by."""

from __future__ import annotations

import numpy as np

__all__ = ["pose_gap2", "kabsch_steps", "point_to_plane_steps"]


def pose_gap2(Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray, mu: np.ndarray, M2: np.ndarray) -> np.ndarray:
    """Mean squared distance between ``Ra p + ta`` and ``Rb p + tb`` over points p with mean ``mu`` (..., 3) and
    second moment ``M2 = mean p p^T`` (..., 3, 3), without the points. Ra, Rb (..., 3, 3), ta, tb (..., 3), all
    broadcast together -> (...)."""
    D = Ra - Rb
    e = ta - tb
    return (np.einsum("...ij,...jk,...ik->...", D, M2, D) + 2 * np.einsum("...i,...ij,...j->...", e, D, mu)
            + np.einsum("...i,...i->...", e, e))


def kabsch_steps(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched Kabsch on the matched pairs: src, dst (B, Nm, 3), w (B, Nm, 1) 0/1 -> dR (B,3,3), dt (B,3)."""
    n = w.sum(1)
    cs = (w * src).sum(1) / n
    cd = (w * dst).sum(1) / n
    H = np.einsum("bni,bnj->bij", (src - cs[:, None]) * w, dst - cd[:, None])
    U, _, Vt = np.linalg.svd(H)
    s = np.sign(np.linalg.det(np.transpose(Vt, (0, 2, 1)) @ np.transpose(U, (0, 2, 1))))
    V = np.transpose(Vt, (0, 2, 1)).copy()
    V[:, :, 2] *= s[:, None]
    dR = V @ np.transpose(U, (0, 2, 1))
    return dR, cd - np.einsum("bij,bj->bi", dR, cs)


def point_to_plane_steps(src: np.ndarray, dst: np.ndarray, nrm: np.ndarray, w: np.ndarray):
    """One Gauss-Newton step of point-to-plane ICP per problem: the increment (dR, dt) with ``src' = dR src + dt``
    minimising ``sum_i w_i ((src_i - dst_i) . n_i)^2`` linearised about the centroid (6x6 normal equations with a
    tiny damping, exact rotation from the axis-angle update). src, dst, nrm (B, Nm, 3), w (B, Nm, 1) 0/1."""
    n = w.sum(1)
    c = (w * src).sum(1) / n
    p = src - c[:, None]
    r = ((src - dst) * nrm).sum(2, keepdims=True) * w
    J = np.concatenate([np.cross(p, nrm), nrm], axis=2) * w  # (B, Nm, 6)
    A = np.einsum("bni,bnj->bij", J, J)
    g = np.einsum("bni,bn->bi", J, r[..., 0])
    tr = np.trace(A, axis1=1, axis2=2)
    A = A + (1e-9 * np.maximum(tr, 1e-12))[:, None, None] * np.eye(6)
    try:
        x = -np.linalg.solve(A, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        x = np.stack([-np.linalg.lstsq(a, v, rcond=None)[0] for a, v in zip(A, g)])
    wv, tau = x[:, :3], x[:, 3:]
    ang = np.linalg.norm(wv, axis=1)
    a = wv / np.where(ang > 1e-15, ang, 1.0)[:, None]
    Kx = np.zeros((len(a), 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -a[:, 2], a[:, 1], -a[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = a[:, 2], -a[:, 1], a[:, 0]
    dR = np.eye(3) + np.sin(ang)[:, None, None] * Kx + (1 - np.cos(ang))[:, None, None] * (Kx @ Kx)
    dR[ang <= 1e-15] = np.eye(3)
    # rotate about the centroid: src' = dR (src - c) + c + tau
    return dR, c + tau - np.einsum("bij,bj->bi", dR, c)


