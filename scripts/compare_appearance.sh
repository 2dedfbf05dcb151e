#!/usr/bin/env bash
# The appearance-backend comparison of docs/training.md#appearance-backends (benchmarks/results_appearance_backends.json): the same
# appearance-only flow (--no-overlap) trained once per backend on the encoder of a trained run, same data,
# schedule (2000-step cosine, stopped at step 1000), seed and draws; then AR on the synthetic split and the real
# images. Needs the encoder run of scripts/train_default_model.sh (R) and `pip install -e ".[onnx]"` for
# dinov2-onnx. About 45 min per backend on one core of the 2-core CPU.
set -euo pipefail
PY=${PY:-.venv/bin/python}
FLOSE=${FLOSE:-.venv/bin/flose}
D=${D:-data}
R=${R:-runs/default}
for APP in xfeat dinov2-onnx; do
  OUT=runs/app_$APP
  mkdir -p $OUT
  cp $R/encoder.safetensors $OUT/
  # the flow phase keeps the run's data settings: the backend is set in the copied config
  $PY -c "import json,sys; c=json.load(open('$R/config.json')); c['appearance']='$APP'; json.dump(c, open('$OUT/config.json','w'), indent=2)"
  OMP_NUM_THREADS=1 $FLOSE train --dataset $D/synth9 --out $OUT --phase flow --no-overlap --steps-flow 2000 --stop-at-step 1000 --threads 1 --seed 0
  OMP_NUM_THREADS=1 $PY benchmarks/bench_hypotheses.py --checkpoint $OUT --steps 2 --hypotheses 1,16 --points 128 --selects depth \
    --sets synthetic,lmo,tyol --out bench_out/app_$APP
done
