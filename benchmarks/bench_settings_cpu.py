"""AR, process-CPU seconds per stage and ICP iterations of inference settings, one after another in one process.

    python -m benchmarks.bench_settings_cpu --dataset data/heldout "" "refine_merge=None" "base=fast,refine_exit=1.0"

Each setting is ``field=value,...`` of :class:`flose.inference.config.InferenceConfig` on the ``accurate`` preset
(``base=PRESET`` picks another; ``""`` is the preset itself; ``solver.X=V`` sets ``SolverParams.X``; ``--checkpoint
RUN`` another model). The stage clock is process time, as in
``bench_stage_cpu``, so other jobs on the cores inflate the seconds far less than wall time; the ICP iteration
counts (the solver's ICP and the dense refinement's) do not depend on the load at all. Poses, AR and iterations
are exact; compare seconds within one run only. The first image is run once before (imports, query features).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import types
from pathlib import Path

import torch

import flose.inference.estimator as estimator_module
import flose.inference.selection as selection_module
import flose.registration.solve as solve_module
from flose.eval.evaluate import evaluate_results
from flose.inference.dataset import predict_dataset
from flose.io.files import write_json
from benchmarks.bench_presets import setting_from_spec


def _count_iterations(module, key: str, counts: dict) -> None:
    """Wrap ``module.icp_batch`` so that the iterations of its problems add up in ``counts[key]``."""
    orig = module.icp_batch

    def counted(jobs, params):
        outs = orig(jobs, params)
        counts[key] = counts.get(key, 0) + sum(o.iterations for o in outs)
        return outs

    module.icp_batch = counted


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("settings", nargs="+")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the rows")
    ap.add_argument("--checkpoint", default=None, help="run directory (default: the packaged checkpoint)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    estimator_module.time = types.SimpleNamespace(perf_counter=time.process_time)
    counts: dict = {}
    _count_iterations(selection_module, "refine_icp_iterations", counts)
    _count_iterations(solve_module, "solver_icp_iterations", counts)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, spec in enumerate(a.settings):
            est = estimator_module.PoseEstimator(a.checkpoint, setting_from_spec(spec, threads=1))
            if k == 0:
                predict_dataset(est, a.dataset, "test", Path(tmp) / "warm.csv", resume=False, progress=False, max_images=1)
            counts.clear()
            csv = Path(tmp) / "run.csv"
            s = predict_dataset(est, a.dataset, "test", csv, resume=False, progress=False)
            sc = evaluate_results(a.dataset, "test", csv, progress=False)
            row = {"setting": spec, "ar": round(sc["bop19_average_recall"], 4),
                   "ar_mssd": round(sc["bop19_average_recall_mssd"], 4), "estimates": s["estimates"],
                   "cpu_s_per_object": {f: round(v, 3) for f, v in s["mean_seconds_per_object"].items() if f != "query_prep"},
                   **counts, "load_average": [round(x, 2) for x in os.getloadavg()]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if a.out is not None:
        write_json(a.out, {"dataset": str(a.dataset), "rows": rows})


if __name__ == "__main__":
    main()
