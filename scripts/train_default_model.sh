#!/usr/bin/env bash
# Reproduces the packaged checkpoint (src/flose/assets/default_model) on a 2-core CPU.
# Run from the repo root with ../shared beside it (only the meshes of the real test sets are used).
# The packaged run: encoder 600 steps (12.2 min), flow stopped by an 80-minute budget at step 1835 of a
# 2000-step cosine schedule (78.5 min, 2.55 s per step, one thread); --stop-at-step replays that stop.
set -euo pipefail
PY=${PY:-.venv/bin/python}
FLOSE=${FLOSE:-.venv/bin/flose}
D=${D:-data}
R=${R:-runs/default}
$PY scripts/make_models.py --out $D/models9
$FLOSE synth --out $D/synth9 --models $D/models9 --scenes 24 --images-per-scene 10 --seed 0 --splits train_pbr
OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $R --preset cpu --phase encoder --threads 1
OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $R --preset cpu --phase flow --steps-flow 2000 --stop-at-step 1835 --threads 1
$FLOSE export --run $R --out src/flose/assets/default_model
