"""One training step of each phase at the paper preset on one GPU: time and peak memory, with and without gradient
checkpointing of the flow model (a benchmark, not a test; ``scripts/gpu_check.sh`` runs it).

    python benchmarks/gpu_step.py                  # CUDA: the paper preset, micro-batch 32, N = 2048, bf16 autocast
    python benchmarks/gpu_step.py --cpu-smoke      # CPU: the same code at micro-batch 2, N = 256, float32

The model is ``FloseModel(FloseConfig.preset_config("paper"))`` with random weights (the cost does not depend on
them). No appearance backend runs: the batch's features are random DINOv2-giant-wide (1536) features projected to
F = 64 by a fixed random projection (standing in for the PCA), so no weights are needed. The batch is the dict
:func:`flose.model.collate` builds plus the trainer's per-sample ``flow_t`` and ``noise``. Each configuration: one
warm-up step, then the mean of ``--iters`` forward + backward + AdamW steps; the peak is
``torch.cuda.max_memory_allocated`` since the configuration started (CPU: not measured, "-").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from flose.config import FloseConfig
from benchmarks.common import train_phase
from flose.model import FloseModel

DINOV2_GIANT_WIDTH = 1536


def random_batch(cfg: FloseConfig, B: int, N: int, device: torch.device, seed: int = 0) -> dict:
    """A training batch of random clouds, labels and appearance features (collate's keys + flow_t, noise)."""
    g = torch.Generator(device="cpu").manual_seed(seed)

    def r(*s):
        return torch.randn(*s, generator=g).to(device)

    def unit(x):
        return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-8)

    b = {"q": 0.3 * r(B, N, 3), "t": 0.3 * r(B, N, 3), "q_nrm": unit(r(B, N, 3)), "t_nrm": unit(r(B, N, 3))}
    b["t_r"] = b["t"] + 0.01 * r(B, N, 3)
    proj = r(DINOV2_GIANT_WIDTH, cfg.feat_dim) / DINOV2_GIANT_WIDTH ** 0.5
    for k in ("feat_q", "feat_t"):
        b[k] = r(B, N, DINOV2_GIANT_WIDTH) @ proj  # raw backbone-wide features -> F (a random "PCA")
    b["y_q"] = (torch.rand(B, N, generator=g) < 0.5).float().to(device)
    b["y_t"] = (torch.rand(B, N, generator=g) < 0.7).float().to(device)
    b["flow_t"] = torch.rand(B, generator=g).clamp(0.01, 1.0).to(device)
    b["noise"] = r(B, 2 * N, 3)
    return b


def time_phase(model: FloseModel, batch: dict, phase: str, iters: int, amp: bool, device: torch.device) -> dict:
    trainable = train_phase(model, phase)
    opt = torch.optim.AdamW(trainable.parameters(), lr=1e-5)
    cuda = device.type == "cuda"

    def step():
        opt.zero_grad(set_to_none=True)
        ctx = torch.autocast(device.type, dtype=torch.bfloat16) if amp else torch.autocast(device.type, enabled=False)
        with ctx:
            loss, _ = model.overlap_loss(batch) if phase == "encoder" else model.flow_loss(batch)
        loss.backward()
        opt.step()
        return float(loss.detach())

    if cuda:
        torch.cuda.synchronize(device)
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    loss = step()  # warm-up (kernels, allocator, AdamW state)
    if cuda:
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        loss = step()
    if cuda:
        torch.cuda.synchronize(device)
    ms = 1000 * (time.perf_counter() - t0) / iters
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if cuda else None
    return {"ms_per_step": ms, "peak_mib": peak, "loss": loss}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-smoke", action="store_true", help="CPU, micro-batch 2, N = 256 (tests the script)")
    ap.add_argument("--micro-batch", type=int, default=None)
    ap.add_argument("--points", type=int, default=None)
    ap.add_argument("--iters", type=int, default=None)
    ap.add_argument("--device", default=None)
    ap.add_argument("--amp", choices=("bf16", "fp32"), default=None, help="default: bf16 on CUDA, fp32 on CPU")
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    B = a.micro_batch or (2 if a.cpu_smoke else 32)
    N = a.points or (256 if a.cpu_smoke else 2048)
    iters = a.iters or (1 if a.cpu_smoke else 3)
    device = torch.device(a.device or ("cpu" if a.cpu_smoke else "cuda"))
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("no CUDA GPU (use --cpu-smoke to test the script on the CPU)")
    if device.type == "cpu":
        torch.set_num_threads(1 if a.cpu_smoke else torch.get_num_threads())
    amp = (a.amp or ("bf16" if device.type == "cuda" else "fp32")) == "bf16"
    cfg = dataclasses.replace(FloseConfig.preset_config("paper"), n_points=N)
    torch.manual_seed(0)
    model = FloseModel(cfg).to(device)
    batch = random_batch(cfg, B, N, device)
    init = {k: v.clone() for k, v in model.state_dict().items()}
    rows = []
    for phase, ckpts in (("encoder", (False,)), ("flow", (False, True))):
        for ck in ckpts:
            model.load_state_dict(init)  # every configuration from the same weights: equal losses with and without
            model.flow.config = dataclasses.replace(model.flow.config, grad_checkpoint=ck)
            r = time_phase(model, batch, phase, iters, amp, device)
            rows.append({"phase": phase, "grad_checkpoint": ck if phase == "flow" else None, "micro_batch": B, "points": N,
                         "amp": "bf16" if amp else "fp32", "device": str(device), **r})
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"gpu_step: paper preset, {sum(p.numel() for p in model.parameters()) / 1e6:.1f}M parameters, {name}")
    print(f"{'phase':8} {'grad ckpt':>9} {'B':>3} {'N':>5} {'amp':>5} {'ms/step':>9} {'peak MiB':>9} {'loss':>8}")
    for r in rows:
        ck = "-" if r["grad_checkpoint"] is None else ("on" if r["grad_checkpoint"] else "off")
        pk = "-" if r["peak_mib"] is None else f"{r['peak_mib']:.0f}"
        print(f"{r['phase']:8} {ck:>9} {r['micro_batch']:>3} {r['points']:>5} {r['amp']:>5} {r['ms_per_step']:>9.1f} {pk:>9} "
              f"{r['loss']:>8.4f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": name, "rows": rows}, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
