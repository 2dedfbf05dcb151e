"""Cost growth: how the seconds (and peak memory) of inference, training, evaluation and data preparation grow with
their sizes, each as a ratio to the smallest setting of the same run (a benchmark, not a test).

    PYTHONPATH=src OMP_NUM_THREADS=1 python -m benchmarks.bench_scale \\
        --out benchmarks/results/scale.json --plot benchmarks/results/scale.png
    python -m benchmarks.bench_scale --sections infer --points 64,128 --steps 1,2     # a part of it

Sections (``--sections``, comma-separated; default all):

- ``infer``: seconds per object of the packaged checkpoint (``InferenceConfig.preset("paper", points=N, steps=K,
  threads=1)``, H = 1, no refinement) against N (``--points``, at K = ``--n-steps``) and against K (``--steps``, at
  N = ``--k-points``), in all and per stage (flow, solver), on the objects of the first ``--infer-images`` images of
  ``--infer-data`` (GT visible masks). Each setting: the objects prepared, one warm-up pass, then ``--repeats`` passes
  calling ``est.estimate`` per image; a pass's value is the mean of the per-object ``times``, the setting's the
  median of the passes. A size of N >= 2048 is skipped (and said so) when one pass would take over ``--max-run``
  seconds, predicted from the last two sizes.
- ``train``: one forward + backward (no optimiser step) of each phase of ``FloseModel(FloseConfig.preset_config("cpu"))``
  (random weights) on a random batch built as ``benchmarks/gpu_step.py`` does, against N (``--train-points``) and the
  micro-batch B (``--micro-batches``), every (phase, N, B) in a fresh subprocess: median of ``--repeats`` steps after
  one warm-up, and ``ru_maxrss`` of that process after the imports and at the end ("RSS+": the difference, what the step
  itself adds).
- ``eval``: :func:`flose.eval.evaluate.evaluate_results` on synthetic test splits of ``--eval-images`` images; the
  estimates are the GT poses turned by up to 5 degrees and moved by ~5 mm (as ``benchmarks/bench_eval.py`` does),
  with and without VSD (``vsd=``); median of ``--repeats``.
- ``data``: :class:`flose.training.data.TrainData` (``FloseConfig.preset_config("tiny")``: ``rgb`` appearance) on
  train_pbr splits of ``--data-images`` images (320x240), each in a fresh subprocess with an empty run folder: seconds
  and ``ru_maxrss``.

The synthetic splits are generated into ``--work`` when absent (``flose synth``: inference 1 scene x 3 images seed
1000; evaluation seed 2000, 5 images per scene; data seed 3000, 320x240, 5 images per scene). Growth per doubling:
2 ** (slope of the least-squares line of log2(value) against log2(size)). One thread (``torch.set_num_threads(1)``):
run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STAGES = ("total", "flow", "solver")


def ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x]


def rss_mib() -> float:
    """Peak RSS of this process (MiB): ``ru_maxrss`` (Linux: KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def hwm_mib() -> float | None:
    """Peak RSS of this process image since its exec (``VmHWM``, MiB; None off Linux): a cross-check of
    :func:`rss_mib`."""
    try:
        line = next(x for x in Path("/proc/self/status").read_text().splitlines() if x.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return None
    return int(line.split()[1]) / 1024


def growth(sizes, values) -> float | None:
    """Ratio per doubling of the size: 2 ** slope of log2(value) on log2(size) (least squares)."""
    pts = [(s, v) for s, v in zip(sizes, values) if v is not None and v > 0]
    if len(pts) < 2:
        return None
    x, y = np.log2([p[0] for p in pts]), np.log2([p[1] for p in pts])
    return float(2 ** np.polyfit(x, y, 1)[0])


def synth(out: Path, scenes: int, per_scene: int, seed: int, split: str, width: int = 640, height: int = 480) -> Path:
    """A synthetic BOP split (generated when absent)."""
    if not (out / split).is_dir():
        from flose.synth import SynthConfig, generate_dataset

        generate_dataset(out, scenes=scenes, images_per_scene=per_scene, seed=seed, splits=(split,),
                         config=SynthConfig(width=width, height=height), overwrite=True)
    return out


# ------------------------------------------------------------------------------------------ inference
def infer_setting(ds, images: dict, points: int, steps: int, repeats: int) -> dict:
    from flose.inference.config import InferenceConfig
    from flose.inference.dataset import image_requests
    from flose.inference.estimator import PoseEstimator

    est = PoseEstimator(None, InferenceConfig.preset("paper", points=points, steps=steps, threads=1))
    reqs = [image_requests(ds, "test", sc, im, tgs, "gt", None)[1] for (sc, im), tgs in images.items()]
    for r in {r.model.obj_id: r for rs in reqs for r in rs}.values():
        est.prepare_object(r.model, r.diameter)

    def one_pass():
        t0 = time.perf_counter()
        ests = [e for rs in reqs for e in est.estimate(rs)]
        return time.perf_counter() - t0, {k: float(np.mean([e.times[k] for e in ests])) for k in STAGES}, len(ests)

    warm, _, n_obj = one_pass()
    passes = [one_pass() for _ in range(repeats)]
    return {"points": points, "steps": steps, "objects": n_obj, "warmup_seconds": warm,
            "pass_seconds": float(np.median([p[0] for p in passes])),
            **{f"{k}_s": float(np.median([p[1][k] for p in passes])) for k in STAGES}}


def section_infer(a) -> dict:
    from benchmarks.common import split_images
    from flose.io.bop import BopDataset

    root = synth(a.infer_data, 1, 3, 1000, "test")
    ds = BopDataset(root)
    images = split_images(ds, "test", a.infer_images)
    by_n, skipped = [], []
    for n in a.points:
        if n >= 2048 and len(by_n) >= 2:
            r = by_n[-1]["pass_seconds"] / by_n[-2]["pass_seconds"]
            predicted = by_n[-1]["pass_seconds"] * r ** np.log2(n / by_n[-1]["points"])
            if predicted > a.max_run:
                skipped.append({"points": n, "predicted_pass_seconds": float(predicted)})
                print(f"infer: N = {n} skipped (one pass predicted {predicted:.0f} s > {a.max_run:.0f} s)", flush=True)
                continue
        by_n.append(infer_setting(ds, images, n, a.n_steps, a.repeats))
        print("infer", json.dumps(by_n[-1]), flush=True)
    by_k = []
    for k in a.steps:
        by_k.append(infer_setting(ds, images, a.k_points, k, a.repeats))
        print("infer", json.dumps(by_k[-1]), flush=True)
    return {"dataset": str(root), "images": len(images), "by_points": by_n, "by_steps": by_k, "skipped": skipped,
            "n_steps": a.n_steps, "k_points": a.k_points}


# ------------------------------------------------------------------------------------------ subprocesses
def child(args: list[str]) -> dict:
    """Run ``python -m benchmarks.bench_scale --child ...`` in a fresh process; its last stdout line (JSON).

    Linux carries ``ru_maxrss`` over fork and exec: a child started from this (large) process would report this
    process's peak. So the child is forked by a fresh ``sh`` (``"$@"; exit $?`` keeps sh from exec'ing it), whose
    own peak is a few MiB."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(
        [str(REPO / "src"), str(REPO), os.environ.get("PYTHONPATH", "")])}
    cmd = ["sh", "-c", '"$@"; exit $?', "sh", sys.executable, "-m", "benchmarks.bench_scale", "--child", *args]
    p = subprocess.run(cmd, cwd=REPO, env=env,
                       capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"child {args} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def child_train(phase: str, points: int, micro_batch: int, repeats: int) -> dict:
    import dataclasses

    import torch

    from benchmarks.common import train_phase
    from benchmarks.gpu_step import random_batch
    from flose.config import FloseConfig
    from flose.model import FloseModel

    torch.set_num_threads(1)
    base = rss_mib()
    cfg = dataclasses.replace(FloseConfig.preset_config("cpu"), n_points=points)
    torch.manual_seed(0)
    model = FloseModel(cfg)
    batch = random_batch(cfg, micro_batch, points, torch.device("cpu"))
    train_phase(model, phase)

    def step():
        t0 = time.perf_counter()
        model.zero_grad(set_to_none=True)
        loss, _ = model.overlap_loss(batch) if phase == "encoder" else model.flow_loss(batch)
        loss.backward()
        return time.perf_counter() - t0

    step()  # warm-up
    s = float(np.median([step() for _ in range(repeats)]))
    return {"phase": phase, "points": points, "micro_batch": micro_batch, "step_s": s, "rss_base_mib": base,
            "peak_rss_mib": rss_mib(), "vmhwm_mib": hwm_mib()}


def child_data(dataset: str, images: int) -> dict:
    from flose.config import FloseConfig
    from flose.training.data import TrainData

    import torch

    torch.set_num_threads(1)
    base = rss_mib()
    with tempfile.TemporaryDirectory() as run:
        t0 = time.perf_counter()
        d = TrainData(FloseConfig.preset_config("tiny"), dataset, "train_pbr", run, progress=False)
        s = time.perf_counter() - t0
    return {"images": images, "instances": d.n_instances, "seconds": s, "rss_base_mib": base,
            "peak_rss_mib": rss_mib(), "vmhwm_mib": hwm_mib()}


def section_train(a) -> dict:
    rows = []
    for phase in ("encoder", "flow"):
        for n in a.train_points:
            for b in a.micro_batches:
                rows.append(child(["train", phase, str(n), str(b), str(a.repeats)]))
                print("train", json.dumps(rows[-1]), flush=True)
    return {"preset": "cpu", "rows": rows}


def section_data(a) -> dict:
    rows = []
    for n in a.data_images:
        root = synth(a.work / f"data{n}", max(1, n // 5), 5, 3000, "train_pbr", 320, 240)
        rows.append(child(["data", str(root), str(n)]))
        print("data", json.dumps(rows[-1]), flush=True)
    return {"preset": "tiny", "resolution": "320x240", "rows": rows}


# ------------------------------------------------------------------------------------------ evaluation
def section_eval(a) -> dict:
    from flose.eval.evaluate import evaluate_results
    from flose.geometry.rigid import axis_angle_to_R
    from flose.io.bop import BopDataset
    from flose.types import Estimate

    rows = []
    for n in a.eval_images:
        root = synth(a.work / f"eval{n}", max(1, n // 5), 5, 2000, "test")
        ds = BopDataset(root)
        rng = np.random.default_rng(0)
        ests = []
        for tg in sorted({(t.scene_id, t.im_id) for t in ds.targets("test")}):
            for g in ds.scene_gt("test", tg[0])[tg[1]]:
                R = axis_angle_to_R(rng.normal(size=3), np.radians(rng.uniform(0, 5))) @ g.R
                ests.append(Estimate(tg[0], tg[1], g.obj_id, float(rng.random()), R, g.t + rng.normal(size=3) * 5, 1.0))
        for vsd in (False, True):
            times = []
            for _ in range(a.repeats):
                t0 = time.perf_counter()
                s = evaluate_results(root, "test", ests, progress=False, vsd=vsd)
                times.append(time.perf_counter() - t0)
            rows.append({"images": n, "targets": len(ds.targets("test")), "estimates": len(ests), "vsd": vsd,
                         "seconds": float(np.median(times)), "ar": s["bop19_average_recall"]})
            print("eval", json.dumps(rows[-1]), flush=True)
    return {"rows": rows}


# ------------------------------------------------------------------------------------------ table, plot
def curves(res: dict) -> list[dict]:
    """Every measured curve: name, size name, sizes, values, unit; with ratios to its first point and its growth."""
    out = []

    def add(name, axis, sizes, values, unit):
        if len(sizes) and values[0]:
            out.append({"curve": name, "axis": axis, "sizes": list(sizes), "values": list(values), "unit": unit,
                        "ratios": [v / values[0] for v in values], "growth_per_doubling": growth(sizes, values)})

    if "infer" in res:
        r = res["infer"]
        for k in STAGES:
            add(f"infer {k}, K = {r['n_steps']}", "N", [x["points"] for x in r["by_points"]],
                [x[f"{k}_s"] for x in r["by_points"]], "s/object")
        for k in STAGES:
            add(f"infer {k}, N = {r['k_points']}", "K", [x["steps"] for x in r["by_steps"]],
                [x[f"{k}_s"] for x in r["by_steps"]], "s/object")
    if "train" in res:
        rows = res["train"]["rows"]
        for ph in ("encoder", "flow"):
            bs = sorted({x["micro_batch"] for x in rows})
            ns = sorted({x["points"] for x in rows})
            pick = {(x["points"], x["micro_batch"]): x for x in rows if x["phase"] == ph}
            for what, val, unit in (("step", lambda x: x["step_s"], "s/step"),
                                    ("RSS+", lambda x: x["peak_rss_mib"] - x["rss_base_mib"], "MiB over imports")):
                for b in bs:
                    add(f"train {ph} {what}, B = {b}", "N", ns, [val(pick[n, b]) for n in ns], unit)
                for n in ns:
                    add(f"train {ph} {what}, N = {n}", "B", bs, [val(pick[n, b]) for b in bs], unit)
    if "eval" in res:
        rows = res["eval"]["rows"]
        for vsd in (False, True):
            sel = [x for x in rows if x["vsd"] == vsd]
            add(f"eval {'MSSD+MSPD+VSD' if vsd else 'MSSD+MSPD'}", "targets", [x["targets"] for x in sel],
                [x["seconds"] for x in sel], "s")
    if "data" in res:
        rows = res["data"]["rows"]
        add("data prep time", "images", [x["images"] for x in rows], [x["seconds"] for x in rows], "s")
        add("data prep peak RSS", "images", [x["images"] for x in rows], [x["peak_rss_mib"] for x in rows], "MiB peak")
        add("data prep RSS+", "images", [x["images"] for x in rows], [x["peak_rss_mib"] - x["rss_base_mib"] for x in rows],
            "MiB over imports")
    return out


def per_doubling(c: dict) -> str:
    return "-" if c["growth_per_doubling"] is None else f"x{c['growth_per_doubling']:.2f}"


def table(cs: list[dict]) -> str:
    lines = [f"{'curve':34} {'size':>8} {'sizes':>18}  {'values':40} {'ratios to first':28} {'per doubling':>12}"]
    for c in cs:
        vals = " ".join(f"{v:.3g}" for v in c["values"])
        rats = " ".join(f"{r:.2f}" for r in c["ratios"])
        g = per_doubling(c)
        lines.append(f"{c['curve']:34} {c['axis']:>8} {','.join(map(str, c['sizes'])):>18}  "
                     f"{vals + ' ' + c['unit']:40} {rats:28} {g:>12}")
    return "\n".join(lines)


def plot(cs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("inference against N", lambda c: c["curve"].startswith("infer") and c["axis"] == "N"),
              ("inference against K", lambda c: c["curve"].startswith("infer") and c["axis"] == "K"),
              ("training step time", lambda c: c["curve"].startswith("train") and "step" in c["curve"]
               and (c["curve"].endswith("B = 1") or c["curve"].endswith(f"N = {min_n(cs)}"))),
              ("training peak RSS over the imports", lambda c: c["curve"].startswith("train") and "RSS" in c["curve"]
               and (c["curve"].endswith("B = 1") or c["curve"].endswith(f"N = {min_n(cs)}"))),
              ("evaluation and data preparation", lambda c: c["curve"].startswith(("eval", "data")))]
    fig, axs = plt.subplots(2, 3, figsize=(15, 9))
    axs = axs.ravel()
    axs[-1].axis("off")
    for ax, (title, keep) in zip(axs, panels):
        top = 1.0
        for c in filter(keep, cs):
            x = np.asarray(c["sizes"], float) / c["sizes"][0]
            top = max(top, x[-1])
            ax.plot(x, c["ratios"], "o-", label=f"{c['curve']} ({c['axis']}; {per_doubling(c)}/doubling)")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log", base=2)
        ax.plot([1, top], [1, top], ":", color="grey", lw=1, label="linear")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("size / smallest size")
        ax.set_ylabel("cost / cost at smallest size")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def min_n(cs):
    return min((min(c["sizes"]) for c in cs if c["curve"].startswith("train") and c["axis"] == "N"), default=0)


# ------------------------------------------------------------------------------------------ main
def main(argv=None) -> dict:
    if argv is None and sys.argv[1:2] == ["--replot"]:  # --replot RESULT.json PLOT.png: the plot of a run again
        plot(json.loads(Path(sys.argv[2]).read_text())["curves"], Path(sys.argv[3]))
        return {}
    if argv is None and sys.argv[1:2] == ["--child"]:
        kind, *rest = sys.argv[2:]
        r = child_train(rest[0], *map(int, rest[1:])) if kind == "train" else child_data(rest[0], int(rest[1]))
        print(json.dumps(r))
        return r
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default="infer,train,eval,data")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "scale",
                    help="where the synthetic splits are generated (kept between runs)")
    ap.add_argument("--infer-data", type=Path, default=Path(tempfile.gettempdir()) / "scale_synth")
    ap.add_argument("--infer-images", type=int, default=1, help="images of the inference split to run (0: all)")
    ap.add_argument("--points", type=ints, default=ints("64,128,256,512,1024,2048,4096"))
    ap.add_argument("--n-steps", type=int, default=2, help="K of the N sweep")
    ap.add_argument("--steps", type=ints, default=ints("1,2,4,8"))
    ap.add_argument("--k-points", type=int, default=256, help="N of the K sweep")
    ap.add_argument("--max-run", type=float, default=60.0, help="skip an N >= 2048 whose pass would take longer (s)")
    ap.add_argument("--train-points", type=ints, default=ints("64,128,256"))
    ap.add_argument("--micro-batches", type=ints, default=ints("1,2,4"))
    ap.add_argument("--eval-images", type=ints, default=ints("15,60"))
    ap.add_argument("--data-images", type=ints, default=ints("20,80"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None, help="JSON of the measurements and curves")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the ratios (needs matplotlib)")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    sections = {"infer": section_infer, "train": section_train, "eval": section_eval, "data": section_data}
    res = {"command": " ".join(["python -m benchmarks.bench_scale", *(argv or sys.argv[1:])]), "threads": 1}
    t0 = time.perf_counter()
    for s in a.sections.split(","):
        ts = time.perf_counter()
        res[s] = sections[s](a)
        res[s]["section_seconds"] = time.perf_counter() - ts
    res["seconds"] = time.perf_counter() - t0
    res["load_average_end"] = list(os.getloadavg())
    res["curves"] = curves(res)
    print(table(res["curves"]))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=2) + "\n")
    if a.plot:
        plot(res["curves"], a.plot)
    return res


if __name__ == "__main__":
    main()
