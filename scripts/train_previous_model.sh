#!/usr/bin/env bash
# Reproduces the checkpoint packaged until 2026-12-22 (90c22f7; docs/training.md#the-previous-packaged-checkpoint)
# on a 2-core CPU, into runs/previous and its export runs/previous_export (R=..., OUT=...), not into the package.
# Run from the repo root with the real test sets' folder beside it (REAL=..., default ../shared/data/real): only their
# meshes are used, never their images (scripts/make_models.py).
# The packaged model has N = 256 points per sample (the cpu preset now defaults to 128: --points 256 keeps it);
# the flow legs take N from the run directory. A model about as good in one 45-minute command:
# docs/training.md#a-useful-model-in-45-minutes.
# The packaged run: encoder 600 steps (12.2 min); flow in three legs, as it happened (--stop-at-step replays
# each stop; every --resume continues from RUN/train_state on the new schedule length):
#   1. stopped by an 80-minute budget at step 1835 of a 2000-step cosine schedule (78.5 min);
#   2. continued on a 4200-step schedule (learning rate back up to 0.6 x its peak), stopped at step 2426;
#   3. continued on a 3100-step schedule (the rate drops to its tail) to the end: 3100 steps, 137.7 min in all
#      (2.5-2.7 s per step, one thread, another job on the second core).
set -euo pipefail
PY=${PY:-.venv/bin/python}
FLOSE=${FLOSE:-.venv/bin/flose}
D=${D:-data}
R=${R:-runs/previous}
$PY scripts/make_models.py --out $D/models9 --real "${REAL:-../shared/data/real}"
$FLOSE synth --out $D/synth9 --models $D/models9 --scenes 24 --images-per-scene 10 --seed 0 --splits train_pbr
OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $R --preset cpu --points 256 --phase encoder --threads 1
OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $R --preset cpu --phase flow --steps-flow 2000 --stop-at-step 1835 --threads 1
OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $R --preset cpu --phase flow --resume --steps-flow 4200 --stop-at-step 2426 --threads 1
OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $R --preset cpu --phase flow --resume --steps-flow 3100 --threads 1
$FLOSE export --run $R --out ${OUT:-runs/previous_export}
