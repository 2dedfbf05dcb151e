#!/usr/bin/env bash
# Reproduces the packaged checkpoint (src/flose/assets/default_model) on a 2-core CPU, one thread per job.
# Run from the repo root with the real test sets' folder beside it (REAL=..., default ../shared/data/real): only their
# meshes are used, never their images (scripts/make_models.py). What each step took and reached:
# docs/training.md#the-packaged-checkpoint.
#   1. 10 meshes: the 8 built-in objects (with the hard label can) + LM-O object 5 + the TYO-L basket; 240 renders.
#   2. encoder: the cpu preset's 2400 steps (19 min).
#   3. flow leg 1: logit-normal t, a 9000-step cosine schedule fitted to a 65-minute budget (5480 steps here).
#   4. flow leg 2: a warm restart from leg 1 (--init: new schedule, warm-up and peak learning rate again, data seed
#      1), fitted to a 72-minute budget.
# Both flow legs are stopped by the clock (--max-minutes fits the cosine to the budget), so another machine does
# another number of steps; the steps this machine did are in the runs' train_report.json.
set -euo pipefail
PY=${PY:-.venv/bin/python}
FLOSE=${FLOSE:-.venv/bin/flose}
D=${D:-data}
R=${R:-runs/default}
export OMP_NUM_THREADS=1
$PY scripts/make_models.py --out $D/models10 --real "${REAL:-../shared/data/real}" --builtin all
$FLOSE synth --out $D/synth10 --models $D/models10 --scenes 24 --images-per-scene 10 --seed 0 --splits train_pbr
$FLOSE train --dataset $D/synth10 --out $R.encoder --preset cpu --phase encoder --threads 1 --seed 0
cp -r $R.encoder $R.leg1
$FLOSE train --dataset $D/synth10 --out $R.leg1 --preset cpu --phase flow --threads 1 --seed 0 \
    --time-dist logit_normal --steps-flow 9000 --max-minutes 65
cp -r $R.encoder $R
$FLOSE train --dataset $D/synth10 --out $R --preset cpu --phase flow --threads 1 --seed 1 --init $R.leg1 \
    --time-dist logit_normal --steps-flow 9000 --max-minutes 72
$FLOSE export --run $R --out src/flose/assets/default_model
