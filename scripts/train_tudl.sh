#!/usr/bin/env bash
# A geometry-only model of the two TUD-L objects (dragon, frog), scored on the 14 real TUD-L scan/model pairs.
# Run from the repo root with ../shared/data/real/tudl_pairs beside it (ROOT=...). The meshes are built from the
# pairs' CAD point samples (model_points.ply: samples of the objects' models, which an instance-level method may
# train on); the scans are test data and are only read by the last step. Results: docs/results.md#real-tud-l-pairs.
set -euo pipefail
PY=${PY:-.venv/bin/python}
FLOSE=${FLOSE:-.venv/bin/flose}
ROOT=${ROOT:-../shared/data/real/tudl_pairs}
D=${D:-data}
R=${R:-runs/tudl}
MINUTES=${MINUTES:-45}
$PY -m benchmarks.tudl_meshes --root "$ROOT" --out $D/tudl_models
$FLOSE -q synth --models $D/tudl_models --out $D/tudl_synth --scenes 24 --images-per-scene 10 --seed 0 --splits train_pbr
OMP_NUM_THREADS=1 $FLOSE -q train --dataset $D/tudl_synth --out $R --preset cpu --no-appearance --max-minutes $MINUTES \
  --threads 1 --seed 0
OMP_NUM_THREADS=1 $PY -m benchmarks.bench_tudl --root "$ROOT" --method flose --checkpoint $R --models $D/tudl_synth/models \
  --starts 3 --points 128 --out ${OUT:-tudl_flose_trained.json}
