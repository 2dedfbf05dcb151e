#!/usr/bin/env bash
# The same runs as equiv.sh with the new CLI (presets named explicitly).
set -euo pipefail
O=${1:?outdir}; mkdir -p "$O"
F=".venv/bin/flose"
export OMP_NUM_THREADS=1
[ -d "$O/synth" ] || $F synth --out "$O/synth" --scenes 3 --images-per-scene 5 --seed 1000 --splits test > /dev/null
for name in synth lmo; do
  d="$O/synth"; [ $name = lmo ] && d=../shared/data/real/lmo
  $F predict --dataset "$d" --out "$O/${name}_paper.csv" --no-resume --threads 1 --preset paper > "$O/${name}_paper.log" 2>&1 || true
  $F predict --dataset "$d" --out "$O/${name}_acc.csv" --no-resume --threads 1 --preset accurate > "$O/${name}_acc.log" 2>&1 || true
done
$F evaluate --dataset ../shared/testvectors/bop_metrics_dataset --results ../shared/testvectors/bop_metrics_dataset/results/vectors_bop-test.csv --out "$O/scores_vec.json" > /dev/null 2>&1 || echo "evaluate vec failed"
$F train --dataset "$O/synth" --split test --out "$O/tiny_run" --preset tiny --steps-encoder 20 --steps-flow 20 --threads 1 --seed 0 > "$O/train.log" 2>&1 || echo "train failed"
