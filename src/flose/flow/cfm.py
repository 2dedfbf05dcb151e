"""Conditional flow matching for Flose: time sampling, probability path, loss, Euler solver.

Split like a flow-matching library: *path* (:func:`interpolate`, :func:`velocity_target`,
:func:`anchored_path`), *time* (:func:`sample_time`), *loss* (:func:`cfm_loss`), *solver*
(:func:`euler_sample`). The network is an opaque ``model_fn(x_t (B, M, 3), t (B,)) -> v_hat (B, M, 3)``,
e.g. ``FlowDiT.velocity_fn(model.prepare(...))``.

Convention (``flose.conventions``, Rectified Point Flow): data ``X(0) = Q u T^r`` at ``t = 0``, Gaussian
noise ``X(1)`` at ``t = 1``, ``X(t) = (1 - t) X(0) + t X(1)``, target velocity ``v = X(1) - X(0)``;
sampling integrates from ``t = 1`` down to ``t = 0`` with ``X <- X - dt * v_hat``.

Layout: ``(B, M, 3)``, rows ``[:n_query]`` = Q (the anchor), rows ``[n_query:]`` = T. The anchor is
clean at every ``t`` (``X(t)[:, :n_query] = Q``) and its velocity target is 0.

Relation to the paper's ``T_hat = T + V``: the Euler result ``T_hat = X_hat(0)[:, n_query:]`` is the
estimate of ``T^r`` itself, row-aligned with ``T`` (point ``i`` of ``T`` corresponds to ``T_hat[i]``).
The flow starts from noise, not from ``T`` (``T`` enters only through the conditioning), so the paper's
displacement ``V`` is *defined* by ``V := T_hat - T`` (with the null field on the Q rows); the pose
solver only needs the pairs ``(T[i], T_hat[i])``. Both are in the normalised frame.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

__all__ = [
    "TIME_DISTS",
    "sample_time",
    "noise_like",
    "interpolate",
    "velocity_target",
    "anchored_path",
    "cfm_loss",
    "euler_sample",
    "edm_coeffs",
    "output_to_velocity",
    "loss_weight",
    "ModelFn",
]

ModelFn = Callable[[Tensor, Tensor], Tensor]

#: the training-time laws :func:`sample_time` draws from
TIME_DISTS = ("u_shaped", "uniform", "logit_normal")


# --------------------------------------------------------------------------------------------------
# time
# --------------------------------------------------------------------------------------------------


def sample_time(
    B: int,
    generator: torch.Generator | None = None,
    kind: str = "u_shaped",
    clamp: tuple[float, float] | None = (0.01, 1.0),
    device: torch.device | str | None = None,
    *,
    a: float = 4.0,
    logit_mean: float = 0.0,
    logit_std: float = 1.0,
) -> Tensor:
    """``B`` training times in ``[0, 1]``, float32, then clamped to ``clamp`` (RPF: ``[0.01, 1]``).

    kinds:
        ``"u_shaped"`` (RPF's default): density ``p(t) = a cosh(a (2t - 1)) / sinh(a)`` on ``[0, 1]``,
            sampled by inverse CDF ``t = (asinh(sinh(a) u) / a + 1) / 2``, ``u ~ U(-1, 1)``. With
            ``a = 4`` the ends are ``cosh(4) ~ 27`` times as likely as ``t = 0.5``: it stresses the
            near-data end (fine alignment) and the near-noise end (the global decision).
        ``"uniform"``: ``U(0, 1)``.
        ``"logit_normal"``: ``sigmoid(N(logit_mean, logit_std^2))`` (SD3-style, mode at 0.5).

    ``generator`` fixes the draw (its device decides where the numbers are drawn; ``device`` is where
    the result goes). The lower clamp avoids the loss spikes of ``t -> 0`` (RPF).
    """
    gdev = generator.device if generator is not None else (device if device is not None else "cpu")
    if kind == "u_shaped":
        u = torch.rand(B, generator=generator, device=gdev) * 2 - 1
        t = (torch.asinh(u * math.sinh(a)) / a + 1) / 2
    elif kind == "uniform":
        t = torch.rand(B, generator=generator, device=gdev)
    elif kind == "logit_normal":
        t = torch.sigmoid(torch.randn(B, generator=generator, device=gdev) * logit_std + logit_mean)
    else:
        raise ValueError(f"unknown time distribution {kind!r}; use u_shaped | uniform | logit_normal")
    if clamp is not None:
        t = t.clamp(clamp[0], clamp[1])
    return t.to(device) if device is not None else t


def noise_like(x0: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """``X(1)``: i.i.d. standard Gaussian of ``x0``'s shape/dtype/device, in the normalised frame
    (unit std per axis; the object itself has diameter 1)."""
    gdev = generator.device if generator is not None else x0.device
    return torch.randn(x0.shape, generator=generator, device=gdev, dtype=x0.dtype).to(x0.device)


# --------------------------------------------------------------------------------------------------
# path
# --------------------------------------------------------------------------------------------------


def _bt(t: Tensor | float, x: Tensor) -> Tensor:
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    return t.reshape(-1, *([1] * (x.dim() - 1))) if t.dim() > 0 else t


def interpolate(x0: Tensor, x1: Tensor, t: Tensor | float) -> Tensor:
    """``X(t) = (1 - t) x0 + t x1``; ``t`` scalar or ``(B,)``."""
    tb = _bt(t, x0)
    return (1 - tb) * x0 + tb * x1


def velocity_target(x0: Tensor, x1: Tensor) -> Tensor:
    """``v = x1 - x0`` (constant along the straight path)."""
    return x1 - x0


def anchored_path(x0: Tensor, x1: Tensor, t: Tensor | float, n_query: int) -> tuple[Tensor, Tensor]:
    """``(x_t, v)`` with the anchor constraint: Q rows at their clean position, velocity 0."""
    x_t = interpolate(x0, x1, t)
    v = velocity_target(x0, x1)
    x_t = torch.cat((x0[:, :n_query], x_t[:, n_query:]), dim=1)
    v = torch.cat((torch.zeros_like(v[:, :n_query]), v[:, n_query:]), dim=1)
    return x_t, v


# --------------------------------------------------------------------------------------------------
# output parametrisation
# --------------------------------------------------------------------------------------------------


def edm_coeffs(t: Tensor, sigma_data: float) -> tuple[Tensor, Tensor]:
    """``(c_skip, c_out)`` of the ``"edm"`` parametrisation on our path ``X(t) = (1 - t) X(0) + t X(1)``.

    With data of per-axis RMS ``sigma_data`` and unit noise, ``c_skip X(t)`` is the best *linear*
    estimate of ``X(0)`` (``c_skip = (1 - t) s^2 / ((1 - t)^2 s^2 + t^2)``) and ``c_out`` the RMS of
    what remains (``c_out = t s / sqrt((1 - t)^2 s^2 + t^2)``), so the network predicts a unit-variance
    residual at every t: no identity map of the noisy input to learn at t ~ 1 (the velocity
    parametrisation must reproduce the noise exactly there) and none to learn at t ~ 0 (c_skip -> 1).
    ``t`` ``(B,)`` -> both ``(B, 1, 1)``.
    """
    t = t.float().reshape(-1, 1, 1)
    s2 = sigma_data ** 2
    den = (1 - t) ** 2 * s2 + t ** 2
    return (1 - t) * s2 / den, t * sigma_data / den.sqrt()


def output_to_velocity(out: Tensor, x_t: Tensor, t: Tensor, param: str = "velocity",
                       sigma_data: float = 0.25) -> Tensor:
    """The network output ``(B, M, 3)`` read as a velocity ``v_hat``.

    ``"velocity"``: ``v_hat = out`` (RPF, the paper). ``"edm"``: ``X0_hat = c_skip X(t) + c_out out``
    and ``v_hat = (X(t) - X0_hat) / t`` (exact for the straight path; ``t >= 0.01`` in training and
    ``t >= 1/K`` in the sampler).
    """
    if param == "velocity":
        return out
    if param != "edm":
        raise ValueError(f"unknown output parametrisation {param!r}; use velocity | edm")
    c_skip, c_out = edm_coeffs(t, sigma_data)
    x0_hat = c_skip * x_t.float() + c_out * out.float()
    return ((x_t.float() - x0_hat) / t.float().reshape(-1, 1, 1).clamp_min(1e-4)).to(out.dtype)


def loss_weight(t: Tensor, param: str = "velocity", sigma_data: float = 0.25) -> Tensor:
    """Per-sample weight ``(B,)`` that turns the velocity MSE into the parametrisation's own loss.

    ``"velocity"``: 1. ``"edm"``: ``t^2 / c_out^2``, i.e. the MSE of the network output against its
    unit-variance target (equal difficulty at every t)."""
    if param == "velocity":
        return torch.ones_like(t, dtype=torch.float32)
    _, c_out = edm_coeffs(t, sigma_data)
    return (t.float() ** 2 / c_out.reshape(-1) ** 2)


# --------------------------------------------------------------------------------------------------
# loss
# --------------------------------------------------------------------------------------------------


def _masked_mean(err: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of ``err (B, L, 3)`` over the rows where ``mask (B, L)`` is true (all rows if None)."""
    if mask is None:
        return err.mean()
    w = mask.to(err.dtype).unsqueeze(-1)
    return (err * w).sum() / (w.sum() * err.shape[-1]).clamp_min(1.0)


def cfm_loss(
    model_fn: ModelFn,
    x0: Tensor,
    n_query: int,
    t: Tensor,
    noise: Tensor,
    *,
    anchor_in_loss: bool = True,
    mask: Tensor | None = None,
    weight: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Flow-matching MSE for one batch.

    Args:
        model_fn: ``(x_t, t) -> v_hat``, both ``(B, M, 3)``.
        x0: data ``X(0) = [Q | T^r]`` ``(B, M, 3)``, normalised frame.
        n_query: rows ``[:n_query]`` are the anchor Q.
        t: ``(B,)`` times (``sample_time``); a scalar is broadcast. ``model_fn`` gets it as ``(B,)`` float32.
        noise: ``X(1)`` ``(B, M, 3)`` (``noise_like``); its Q rows are ignored.
        anchor_in_loss: ``True`` (default, as RPF's anchored mode: target 0 on the anchor and a plain
            mean over all ``M`` rows, so the network also learns the null field on Q). ``False``: mean
            over the T rows only (the Q outputs are then unconstrained; the sampler resets them anyway).
        mask: optional ``(B, M)`` bool, False rows (e.g. padding duplicates) excluded from every mean.
        weight: optional ``(B,)`` per-sample weights of the squared error (:func:`loss_weight`).

    Returns:
        ``(loss, parts)``: ``loss`` scalar float32 with grad; ``parts`` detached scalars: ``loss``,
        ``loss_target`` (T rows), ``loss_anchor`` (Q rows), ``v_pred_norm`` / ``v_norm`` (mean per-point
        norms on T rows), ``t_mean``.
    """
    if x0.shape != noise.shape:
        raise ValueError(f"x0 {tuple(x0.shape)} and noise {tuple(noise.shape)} differ")
    t = torch.as_tensor(t, dtype=torch.float32, device=x0.device)
    if t.dim() == 0:
        t = t.expand(x0.shape[0])
    x_t, v = anchored_path(x0, noise, t, n_query)
    v_hat = model_fn(x_t, t).float()
    if v_hat.shape != v.shape:
        raise ValueError(f"model_fn returned {tuple(v_hat.shape)}, expected {tuple(v.shape)}")
    err = (v_hat - v.float()) ** 2  # (B, M, 3)
    if weight is not None:
        err = err * weight.float().reshape(-1, 1, 1)
    mq = mask[:, :n_query] if mask is not None else None
    mt = mask[:, n_query:] if mask is not None else None
    loss_t = _masked_mean(err[:, n_query:], mt)
    loss_q = _masked_mean(err[:, :n_query], mq)
    loss = _masked_mean(err, mask) if anchor_in_loss else loss_t
    with torch.no_grad():
        parts = {
            "loss": loss.detach(),
            "loss_target": loss_t.detach(),
            "loss_anchor": loss_q.detach(),
            "v_pred_norm": v_hat[:, n_query:].norm(dim=-1).mean(),
            "v_norm": v[:, n_query:].float().norm(dim=-1).mean(),
            "t_mean": t.float().mean(),
        }
    return loss, parts


# --------------------------------------------------------------------------------------------------
# solver
# --------------------------------------------------------------------------------------------------


def euler_sample(
    model_fn: ModelFn,
    x1: Tensor,
    q_clean: Tensor,
    steps: int,
    *,
    return_trajectory: bool = False,
    enable_grad: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """``K = steps`` uniform Euler steps from ``t = 1`` to ``t = 0``; returns ``T_hat (B, N_t, 3)``.

    ``x <- x - dt * model_fn(x, t_k)`` with ``dt = 1 / K``, ``t_k = 1 - k dt`` (k = 0..K-1), and the
    anchor rows reset to ``q_clean`` before the first and after every step (so ``model_fn`` always
    sees the clean Q). ``x1 (B, M, 3)`` is the starting noise (its Q rows are ignored),
    ``q_clean (B, n_query, 3)`` the anchor. The model is called with ``t`` as a ``(B,)`` float32 tensor.

    With ``return_trajectory=True`` returns ``(T_hat, traj)``, ``traj (K + 1, B, M, 3)`` the states
    at ``t = 1, 1 - dt, ..., 0`` (``traj[-1]`` is the full ``X_hat(0) = [Q | T_hat]``).
    Runs without autograd unless ``enable_grad``.
    """
    if steps < 1:
        raise ValueError("steps must be >= 1")
    B, M, _ = x1.shape
    nq = q_clean.shape[1]
    if q_clean.shape[0] != B or nq >= M:
        raise ValueError(f"q_clean {tuple(q_clean.shape)} does not fit x1 {tuple(x1.shape)}")
    dt = 1.0 / steps
    with torch.set_grad_enabled(enable_grad):
        x = torch.cat((q_clean.to(x1.dtype), x1[:, nq:]), dim=1)
        traj = [x] if return_trajectory else None
        for k in range(steps):
            t = torch.full((B,), 1.0 - k * dt, dtype=torch.float32, device=x1.device)
            v = model_fn(x, t)
            x = x - dt * v.to(x.dtype)
            x = torch.cat((q_clean.to(x.dtype), x[:, nq:]), dim=1)
            if traj is not None:
                traj.append(x)
    T_hat = x[:, nq:]
    if return_trajectory:
        return T_hat, torch.stack(traj, dim=0)
    return T_hat
