"""Speed and memory of the overlap encoder Phi (flose.features.overlap.encoder).

For every preset (cpu, paper), points per cloud N and dtype (fp32, bf16 autocast) this measures, on a
batch of toy samples (box-with-bump surfaces, see ``tests.helpers.toy_overlap.make_toy_overlap_batch``):

* ``fwd_s`` / ``bwd_s``: one training forward (train mode, with grad) and its backward (BCE on both clouds);
* ``infer_s``: ``model.features`` in eval mode under ``torch.inference_mode``;
* ``peak_mb``: peak memory of the training step -- on CUDA ``torch.cuda.max_memory_allocated``; on CPU the
  growth of the process's peak RSS (``ru_maxrss``) over its RSS just before the first step (each
  configuration runs in a fresh subprocess so the numbers do not mix);
* ``share``: fraction of the forward time spent in the components (CPE voxel convs, patch attention,
  cross-cloud Q<->T blocks, MLPs, pooling/unpooling, level building), by wall-time hooks.

bf16 on CPUs without AVX512-BF16/AMX is emulated and very slow; configurations whose estimated step time
(fp32 time x the measured bf16/fp32 matmul slowdown) exceeds ``--max-seconds`` are skipped and recorded
as such. Run it from the repository root as a module (it imports the toy task from ``tests.helpers``):
``python -m benchmarks.bench_overlap --out results/bench_overlap.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

from flose.features.overlap.encoder import OverlapEncoder
from flose.features.overlap.layers import (
    MLP, CrossCloudBlock, GridPooling, GridUnpooling, SerializedAttention, VoxelConv,
)
from flose.features.overlap.levels import build_levels
from flose.features.overlap.losses import overlap_loss
from tests.helpers.toy_overlap import make_toy_overlap_batch

REPO = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _component_hooks(model):
    kinds = {VoxelConv: "cpe_conv", SerializedAttention: "patch_attn", CrossCloudBlock: "cross_block", MLP: "mlp",
             GridPooling: "pool", GridUnpooling: "unpool"}
    acc: dict[str, float] = {}
    handles = []
    for mod in model.modules():
        kind = next((k for c, k in kinds.items() if type(mod) is c), None)
        if kind is None:
            continue
        def pre(m, inp, kind=kind):
            m._t0 = time.perf_counter()

        def post(m, inp, out, kind=kind):
            acc[kind] = acc.get(kind, 0.0) + time.perf_counter() - m._t0

        handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post)]
    return acc, handles


def run_one(preset_name: str, n: int, batch: int, dtype: str, device: str, repeats: int, warmup: int) -> dict:
    torch.manual_seed(0)
    model = OverlapEncoder(preset_name).to(device)
    data = make_toy_overlap_batch(batch, n, generator=torch.Generator().manual_seed(0))
    args = [data[k].to(device) for k in ("q_xyz", "q_nrm", "t_xyz", "t_nrm")]
    labels = torch.cat([data["y_q"], data["y_t"]], 1).to(device)
    use_ac = dtype == "bf16"

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    def step():
        model.train()
        t0 = time.perf_counter()
        with torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=use_ac):
            out = model(*args)
            loss = overlap_loss(torch.cat([out["logit_q"], out["logit_t"]], 1), labels)
        sync()
        t1 = time.perf_counter()
        model.zero_grad(set_to_none=True)
        loss.backward()
        sync()
        return t1 - t0, time.perf_counter() - t1

    rss0 = _rss_mb()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for _ in range(warmup):
        step()
    fwd, bwd = [], []
    for _ in range(repeats):
        f, b = step()
        fwd.append(f)
        bwd.append(b)
    peak = torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else _maxrss_mb() - rss0

    model.eval()
    inf = []
    with torch.inference_mode(), torch.autocast(device_type=device, dtype=torch.bfloat16, enabled=use_ac):
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.features(*args)
            sync()
            inf.append(time.perf_counter() - t0)
        acc, handles = _component_hooks(model)
        t0 = time.perf_counter()
        model.features(*args)
        sync()
        total = time.perf_counter() - t0
        for h in handles:
            h.remove()
        xyz = torch.cat([args[0], args[2]], 1).reshape(-1, 3)
        nrm = torch.cat([args[1], args[3]], 1).reshape(-1, 3)
        cloud = (2 * torch.arange(batch, device=device)[:, None] + (torch.arange(2 * n, device=device) >= n)[None]).reshape(-1)
        t0 = time.perf_counter()
        levels = build_levels(xyz, nrm, cloud, 2 * batch, model.cfg)
        sync()
        acc["build_levels"] = time.perf_counter() - t0
    # MLP time inside cross-cloud blocks is counted in both "mlp" and "cross_block"
    share = {k: round(v / total, 4) for k, v in sorted(acc.items())}
    med = lambda v: sorted(v)[len(v) // 2]
    return {
        "preset": preset_name, "n_per_cloud": n, "batch": batch, "dtype": dtype, "device": device,
        "params": sum(p.numel() for p in model.parameters() if p.requires_grad), "fwd_s": med(fwd), "bwd_s": med(bwd), "step_s": med(fwd) + med(bwd),
        "infer_s": med(inf), "peak_mb": round(peak, 1), "points_per_level": [lv.num_points for lv in levels],
        "share_of_forward": share, "threads": torch.get_num_threads(),
    }


def bf16_slowdown() -> float:
    """Measured time ratio bf16 / fp32 of a mid-size matmul on this CPU."""
    a = torch.randn(512, 256)
    w = torch.randn(256, 256)
    ratios = []
    for dt in (torch.float32, torch.bfloat16):
        x, y = a.to(dt), w.to(dt)
        x @ y
        t0 = time.perf_counter()
        for _ in range(5):
            x @ y
        ratios.append(time.perf_counter() - t0)
    return ratios[1] / ratios[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    p.add_argument("--n", nargs="+", type=int, default=[512, 1024, 2048, 4096])
    p.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"])
    p.add_argument("--batch", type=int, default=1, help="samples per batch (each = Q + T, N points each)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--max-seconds", type=float, default=120.0, help="skip configs estimated slower than this")
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one config, print JSON
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.one:
        cfg = json.loads(a.one)
        print("RESULT " + json.dumps(run_one(**cfg)), flush=True)
        return

    slow = bf16_slowdown() if a.device == "cpu" else 1.0
    results, fp32_time = [], {}
    for preset_name in a.presets:
        for n in a.n:
            for dtype in a.dtypes:
                est = None
                if dtype == "bf16" and (preset_name, n) in fp32_time:
                    est = fp32_time[(preset_name, n)] * (1 + slow) / 2 * (a.warmup + 2 * a.repeats + 2)
                elif (preset_name, n // 2) in fp32_time:
                    est = fp32_time[(preset_name, n // 2)] * 2.2 * (a.warmup + 2 * a.repeats + 2)
                    if dtype == "bf16":
                        est *= (1 + slow) / 2
                if est is not None and est > a.max_seconds * (a.warmup + 2 * a.repeats + 2):
                    rec = {"preset": preset_name, "n_per_cloud": n, "dtype": dtype, "skipped": f"estimated step {est / (a.warmup + 2 * a.repeats + 2):.0f} s > --max-seconds"}
                    print(json.dumps(rec), flush=True)
                    results.append(rec)
                    continue
                one = dict(preset_name=preset_name, n=n, batch=a.batch, dtype=dtype, device=a.device, repeats=a.repeats, warmup=a.warmup)
                cmd = [sys.executable, "-m", "benchmarks.bench_overlap", "--out", "-", "--one", json.dumps(one)] + (["--threads", str(a.threads)] if a.threads else [])
                try:
                    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=a.max_seconds * (a.warmup + 2 * a.repeats + 2) + 60)
                    line = next((l for l in proc.stdout.splitlines() if l.startswith("RESULT ")), None)
                    rec = json.loads(line[7:]) if line else {"preset": preset_name, "n_per_cloud": n, "dtype": dtype, "error": proc.stderr[-2000:]}
                except subprocess.TimeoutExpired:
                    rec = {"preset": preset_name, "n_per_cloud": n, "dtype": dtype, "error": "timeout"}
                if dtype == "fp32" and "step_s" in rec:
                    fp32_time[(preset_name, n)] = rec["step_s"]
                print(json.dumps(rec), flush=True)
                results.append(rec)
    meta = {
        "torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
        "bf16_matmul_slowdown_vs_fp32": round(slow, 2), "loadavg_at_end": os.getloadavg(),
        "device_name": torch.cuda.get_device_name() if a.device == "cuda" else platform.processor(),
    }
    if a.out != "-":
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=1)
    print(json.dumps(meta))


if __name__ == "__main__":
    main()
