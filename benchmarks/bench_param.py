"""Output parametrisation of the flow model: "velocity" (RPF / the paper) vs "edm" (unit-variance residual of the
optimal linear x0 estimate; ``flose.flow.cfm.edm_coeffs``), same DiT (cpu preset), same data, same optimiser.

Task: 4 fixed instances of a rotated, re-sampled ellipsoid (N = 64) with informative appearance-like features
(each target point's feature = its query partner's + noise); fresh t and noise every step (unlike the fixed-batch
overfit test), so the model must learn the conditional flow. Reports the median |T_hat - T^r| (diameters) and
the inlier ratio at 5 % after every 100 steps, for K = 1 and 10 Euler steps.

    python -m benchmarks.bench_param [--steps 600] [--lr 1e-3] [--out bench_param.json]
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from flose.flow.cfm import cfm_loss, euler_sample, loss_weight, noise_like, sample_time
from flose.flow.dit import DiTConfig, FlowDiT
from flose.flow.encoding import fuse_features
from flose.geometry.rigid import random_rotation


def l2n(x):
    return x / x.norm(dim=-1, keepdim=True)


def problem(B=4, N=64, seed=0):
    import numpy as np

    g = torch.Generator().manual_seed(seed)
    Q = l2n(torch.randn(B, N, 3, generator=g)) * torch.tensor([0.5, 0.3, 0.15])
    perm = torch.randperm(N, generator=g)
    Tr = Q[:, perm] + 0.005 * torch.randn(B, N, 3, generator=g)
    rng = np.random.default_rng(seed)
    R = torch.stack([torch.as_tensor(random_rotation(rng), dtype=torch.float32) for _ in range(B)])
    T = Tr @ R.transpose(1, 2)
    fq = torch.randn(B, N, 64, generator=g)
    ft = fq[:, perm] + 0.3 * torch.randn(B, N, 64, generator=g)
    feats = fuse_features(torch.randn(B, 2 * N, 64, generator=g), torch.cat([fq, ft], 1))
    normals = l2n(torch.randn(B, 2 * N, 3, generator=g))
    return dict(Q=Q, Tr=Tr, x0=torch.cat([Q, Tr], 1), coords=torch.cat([Q, T], 1), normals=normals, feats=feats, N=N)


def run(param: str, steps: int, lr: float, pb: dict) -> list[dict]:
    torch.manual_seed(0)
    model = FlowDiT(DiTConfig.preset("cpu", param=param))
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=0.0)
    N, x0, B = pb["N"], pb["x0"], pb["x0"].shape[0]
    rows, t0 = [], time.perf_counter()
    for s in range(steps):
        t = sample_time(B)
        cond = model.prepare(pb["feats"], pb["coords"], pb["normals"], N)
        loss, _ = cfm_loss(model.velocity_fn(cond), x0, N, t, noise_like(x0), anchor_in_loss=param == "velocity",
                           weight=None if param == "velocity" else loss_weight(t, param, model.config.sigma_data))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (s + 1) % 100 == 0:
            with torch.no_grad():
                cond = model.prepare(pb["feats"], pb["coords"], pb["normals"], N)
                for K in (1, 10):
                    th = euler_sample(model.velocity_fn(cond), torch.randn_like(x0), pb["Q"], K)
                    e = (th - pb["Tr"]).norm(dim=-1)
                    r = {"param": param, "step": s + 1, "K": K, "median_err_diam": float(e.median()),
                         "inlier_5pct": float((e < 0.05).float().mean()), "seconds": time.perf_counter() - t0}
                    rows.append(r)
                    print(json.dumps(r), flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    pb = problem()
    rows = run("velocity", a.steps, a.lr, pb) + run("edm", a.steps, a.lr, pb)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
