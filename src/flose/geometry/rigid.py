"""Rigid transforms in SE(3). Poses map model -> camera, lengths in mm (see :mod:`flose.conventions`)."""

from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,3), (3,) -> (4,4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``x' = R x + t``: returns ``(R^T, -R^T t)``."""
    Rt = np.asarray(R).T
    return Rt, -Rt @ np.asarray(t).reshape(3)


def compose(R1, t1, R2, t2) -> tuple[np.ndarray, np.ndarray]:
    """``(R1, t1) o (R2, t2)``: apply 2 first, then 1."""
    return R1 @ R2, R1 @ np.asarray(t2).reshape(3) + np.asarray(t1).reshape(3)


def transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,3) points -> ``R p + t`` (N,3)."""
    return points @ np.asarray(R).T + np.asarray(t).reshape(1, 3)


def axis_angle_to_R(axis, angle: float) -> np.ndarray:
    """Rodrigues: rotation by ``angle`` radians about ``axis`` (normalised here)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * Kx + (1 - np.cos(angle)) * (Kx @ Kx)


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotations, degrees."""
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation (from a uniform unit quaternion)."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera pose of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down).

    Returns ``(R, t)`` with ``x_cam = R x_world + t``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, z)) > 0.999:
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid transform with ``dst ~ R src + t`` (Kabsch/Umeyama, no scale).

    src, dst: (N,3) corresponding points; weights: (N,) non-negative or None.

    The solvers' hot loops use batched forms of the same algorithm in their own array library:
    :func:`flose.registration.ransac.kabsch_batched` (torch, on the solver's device, thousands of minimal sets at
    once) and ``flose.registration.icp_steps.kabsch_steps`` (numpy, masked weights of every ICP problem at once); they
    are kept apart because folding them into this function would change the solvers' floating-point results.
    """
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / max(w.sum(), 1e-12)
    cs = (w[:, None] * src).sum(0)
    cd = (w[:, None] * dst).sum(0)
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    R = np.asarray(R, dtype=np.float64)
    return R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
