"""Benchmark of the flow model: forward time vs points and precision, Euler sampling time vs steps.

    python -m benchmarks.bench_flow --out bench_flow.json                 # full grid
    python -m benchmarks.bench_flow --quick --out bench_flow_quick.json   # a few minutes on 2 CPU cores

Times are the minimum over ``--repeats`` (robust to other load on a shared machine; medians are in
the JSON). Forward: ``FlowDiT.forward`` with a prepared (cached) condition, ``B = 1``, ``N`` points per part
(``M = 2N`` tokens), inference mode, fp32 vs ``torch.autocast(bf16)``. ``prepare`` (once per object)
is timed separately. Euler: ``euler_sample`` for each ``K`` (``prepare`` included once), from which a
per-step cost is fitted (``time = a + b K``). Growth with ``N`` is reported as the log-log slope between
successive sizes (1 = linear, 2 = quadratic: attention).

A configuration is skipped (recorded as ``skipped``) when its predicted time, extrapolated from the
previous size with a quadratic law, exceeds ``--max-call-s``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from contextlib import nullcontext
from pathlib import Path

import torch

from flose.flow.cfm import euler_sample
from flose.flow.dit import DiTConfig, FlowDiT
from flose.flow.encoding import l2_normalize


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device, dtype: str):
    if dtype == "fp32":
        return nullcontext()
    return torch.autocast(device.type, dtype={"bf16": torch.bfloat16, "fp16": torch.float16}[dtype])


def _model(preset: str, device: torch.device, seed: int = 0) -> FlowDiT:
    torch.manual_seed(seed)
    m = FlowDiT(DiTConfig.preset(preset)).to(device).eval()
    with torch.no_grad():  # non-zero adaLN / head so the run is representative (timing only)
        for p in m.parameters():
            if torch.count_nonzero(p) == 0:
                p.normal_(0, 0.02)
    return m


def _inputs(N: int, device: torch.device, feat_dim: int = 64, B: int = 1):
    g = torch.Generator().manual_seed(0)
    M = 2 * N
    feats = l2_normalize(torch.randn(B, M, feat_dim, generator=g))
    coords = 0.3 * torch.randn(B, M, 3, generator=g)
    normals = l2_normalize(torch.randn(B, M, 3, generator=g))
    x = torch.randn(B, M, 3, generator=g)
    return [a.to(device) for a in (feats, coords, normals, x)]


def _time(fn, device, repeats: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    _sync(device)
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        out.append(time.perf_counter() - t0)
    return out


def bench_forward(preset, N, dtype, device, repeats, warmup):
    model = _model(preset, device)
    feats, coords, normals, x = _inputs(N, device)
    t = torch.full((1,), 0.5, device=device)
    with torch.inference_mode(), _autocast(device, dtype):
        prep = _time(lambda: model.prepare(feats, coords, normals, N), device, max(1, repeats), min(warmup, 1))
        cond = model.prepare(feats, coords, normals, N)
        fwd = _time(lambda: model(x, t, cond), device, repeats, warmup)
    return {
        "preset": preset, "params": sum(p.numel() for p in model.parameters()), "N": N, "M": 2 * N, "dtype": dtype,
        "forward_ms_median": 1e3 * statistics.median(fwd), "forward_ms_min": 1e3 * min(fwd),
        "prepare_ms_median": 1e3 * statistics.median(prep), "repeats": repeats,
    }


def bench_euler(preset, N, dtype, Ks, device, repeats, warmup):
    model = _model(preset, device)
    feats, coords, normals, x = _inputs(N, device)
    rows = []
    with torch.inference_mode(), _autocast(device, dtype):
        _time(lambda: model(x, torch.full((1,), 0.5, device=device), model.prepare(feats, coords, normals, N)),
              device, 1, warmup)
        for K in Ks:
            def run():
                cond = model.prepare(feats, coords, normals, N)
                return euler_sample(model.velocity_fn(cond), x, coords[:, :N], steps=K)

            ts = _time(run, device, repeats, 0)
            rows.append({"preset": preset, "N": N, "dtype": dtype, "K": K,
                         "total_ms_median": 1e3 * statistics.median(ts), "total_ms_min": 1e3 * min(ts)})
    # least squares time = a + b K
    ks = [r["K"] for r in rows]
    ys = [r["total_ms_min"] for r in rows]
    if len(ks) >= 2:
        km, ym = sum(ks) / len(ks), sum(ys) / len(ys)
        b = sum((k - km) * (y - ym) for k, y in zip(ks, ys)) / max(sum((k - km) ** 2 for k in ks), 1e-12)
        fit = {"fixed_ms": ym - b * km, "per_step_ms": b}
    else:
        fit = None
    return rows, fit


def _slopes(rows):
    out = []
    for a, b in zip(rows[:-1], rows[1:]):
        if "forward_ms_median" in a and "forward_ms_median" in b:
            out.append({"preset": a["preset"], "dtype": a["dtype"], "N_from": a["N"], "N_to": b["N"],
                        "loglog_slope": math.log(b["forward_ms_min"] / a["forward_ms_min"]) / math.log(b["N"] / a["N"])})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="JSON output path")
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--n", default="256,512,1024,2048", help="points per part")
    ap.add_argument("--dtypes", default="fp32,bf16", help="fp32,bf16[,fp16]")
    ap.add_argument("--k", default="1,5,10,20,50", help="Euler step counts")
    ap.add_argument("--euler-presets", default="cpu")
    ap.add_argument("--euler-n", type=int, default=512)
    ap.add_argument("--euler-dtypes", default="fp32")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: leave)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--max-call-s", type=float, default=60.0,
                    help="skip a config whose predicted single-call time exceeds this")
    ap.add_argument("--quick", action="store_true",
                    help="repeats 2, Euler at N=256 with K=1,5,10,20,50, --max-call-s 20")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeats, args.euler_n, args.max_call_s = 2, 256, min(args.max_call_s, 20.0)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    presets = [p for p in args.presets.split(",") if p]
    Ns = [int(n) for n in args.n.split(",") if n]
    dtypes = [d for d in args.dtypes.split(",") if d]
    Ks = [int(k) for k in args.k.split(",") if k]

    meta = {
        "torch": torch.__version__, "device": str(device), "python": platform.python_version(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads(),
        "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "platform": platform.platform(), "date": time.strftime("%Y-%m-%d %H:%M:%S"), "batch": 1,
        "repeats": args.repeats,
    }
    print(f"# bench_flow  torch {meta['torch']}  device {device}  cpu {meta['cpu_capability']}  "
          f"threads {meta['threads']}  gpu {meta['gpu']}")

    fwd_rows = []
    print(f"\n{'preset':<7}{'params':>12}{'N/part':>8}{'dtype':>6}{'fwd ms min':>12}{'fwd ms med':>12}{'prepare ms':>12}")
    for preset in presets:
        for dtype in dtypes:
            prev = None
            for N in Ns:
                if prev is not None and prev["forward_ms_min"] / 1e3 * (N / prev["N"]) ** 2 > args.max_call_s:
                    row = {"preset": preset, "N": N, "dtype": dtype, "skipped": f"predicted > {args.max_call_s} s"}
                    fwd_rows.append(row)
                    print(f"{preset:<7}{'':>12}{N:>8}{dtype:>6}{'skipped':>12}")
                    continue
                row = bench_forward(preset, N, dtype, device, args.repeats, args.warmup)
                fwd_rows.append(row)
                prev = row
                print(f"{preset:<7}{row['params']:>12,}{N:>8}{dtype:>6}{row['forward_ms_min']:>12.1f}"
                      f"{row['forward_ms_median']:>12.1f}{row['prepare_ms_median']:>12.1f}", flush=True)

    slopes = []
    for preset in presets:
        for dtype in dtypes:
            slopes += _slopes([r for r in fwd_rows if r["preset"] == preset and r["dtype"] == dtype and "skipped" not in r])
    if slopes:
        print("\ngrowth with N (log-log slope of forward time)")
        for s in slopes:
            print(f"  {s['preset']:<6}{s['dtype']:>5}  {s['N_from']:>5} -> {s['N_to']:<5} {s['loglog_slope']:.2f}")

    ratios = []
    for preset in presets:
        for N in Ns:
            a = next((r for r in fwd_rows if r["preset"] == preset and r["N"] == N and r["dtype"] == "fp32" and "skipped" not in r), None)
            b = next((r for r in fwd_rows if r["preset"] == preset and r["N"] == N and r["dtype"] != "fp32" and "skipped" not in r), None)
            if a and b:
                ratios.append({"preset": preset, "N": N, "dtype": b["dtype"],
                               "speedup_vs_fp32": a["forward_ms_min"] / b["forward_ms_min"]})
    if ratios:
        print("\nlow precision speed-up vs fp32 (>1: faster)")
        for r in ratios:
            print(f"  {r['preset']:<6} N={r['N']:<5} {r['dtype']}: x{r['speedup_vs_fp32']:.2f}")

    euler_rows, fits = [], []
    for preset in [p for p in args.euler_presets.split(",") if p]:
        for dtype in [d for d in args.euler_dtypes.split(",") if d]:
            print(f"\nEuler sampling  preset {preset}  N/part {args.euler_n}  {dtype}")
            print(f"{'K':>5}{'total ms':>12}{'ms/step':>10}  (min of repeats)")
            rows, fit = bench_euler(preset, args.euler_n, dtype, Ks, device, args.repeats, args.warmup)
            for r in rows:
                print(f"{r['K']:>5}{r['total_ms_min']:>12.1f}{r['total_ms_min'] / r['K']:>10.1f}")
            if fit:
                print(f"  fit: total = {fit['fixed_ms']:.1f} ms + K x {fit['per_step_ms']:.1f} ms")
                fits.append({"preset": preset, "N": args.euler_n, "dtype": dtype, **fit})
            euler_rows += rows

    result = {"meta": meta, "forward": fwd_rows, "growth": slopes, "precision": ratios,
              "euler": euler_rows, "euler_fit": fits}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
