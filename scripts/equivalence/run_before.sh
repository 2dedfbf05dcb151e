#!/usr/bin/env bash
# Behaviour-equivalence fingerprint of a Flose checkout (run from the repo root): poses, evaluator scores and
# training losses, each reduced to a sha256. Usage: equiv.sh OUTDIR
set -euo pipefail
O=${1:?outdir}; mkdir -p "$O"
F=".venv/bin/flose"
export OMP_NUM_THREADS=1
ACC="--steps 2 --hypotheses 16 --points 128 --select depth+appearance --refine 4"
[ -d "$O/synth" ] || $F synth --out "$O/synth" --scenes 3 --images-per-scene 5 --seed 1000 --splits test > /dev/null
for name in synth lmo; do
  d="$O/synth"; [ $name = lmo ] && d=../shared/data/real/lmo
  $F predict --dataset "$d" --out "$O/${name}_paper.csv" --no-resume --threads 1 > "$O/${name}_paper.log" 2>&1
  $F predict --dataset "$d" --out "$O/${name}_acc.csv" --no-resume --threads 1 $ACC > "$O/${name}_acc.log" 2>&1
done
$F evaluate --dataset ../shared/testvectors/bop_metrics_dataset --results "$(ls ../shared/testvectors/bop_metrics_dataset/results/*.csv | head -1)" --out "$O/scores_vec.json" > /dev/null 2>&1 || echo "evaluate vec failed"
$F train --dataset "$O/synth" --split test --out "$O/tiny_run" --preset tiny --steps-encoder 20 --steps-flow 20 --threads 1 --seed 0 > "$O/train.log" 2>&1 || echo "train failed"
cd "$O"
for f in synth_paper.csv synth_acc.csv lmo_paper.csv lmo_acc.csv; do
  # poses without the time column (col 8)
  echo "$f $(cut -d, -f1-7 $f | sha256sum | cut -c1-16)"
done
python3 - <<'PY'
import json,hashlib
s=json.load(open("scores_vec.json")); s.pop("eval_seconds",None)
print("scores_vec", hashlib.sha256(json.dumps(s,sort_keys=True).encode()).hexdigest()[:16])
PY
for f in tiny_run/*metrics*.csv; do echo "$f $(cut -d, -f1-5 $f | sha256sum | cut -c1-16)"; head -3 $f; done
