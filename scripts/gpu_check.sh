#!/usr/bin/env bash
# The GPU check of the "Scale" work: at most ~5 minutes on one GPU, one table at the end.
#
#   scripts/gpu_check.sh               # on a CUDA machine
#   scripts/gpu_check.sh --cpu-smoke   # the same steps on the CPU at tiny sizes (tests the script itself)
#
# 1. pytest -m cuda: the CUDA-marked tests (tests/test_device.py: CPU and GPU give the same poses in fp32 and
#    bf16; one training step of each phase on the GPU)
# 2. benchmarks/gpu_step.py: one training step of each phase at the paper preset (micro-batch 32, N = 2048,
#    random DINOv2-giant-wide features, no weights), with and without grad checkpointing, peak memory
# 3. flose predict --device cuda (packaged checkpoint) on a small synthetic split
# Environment: PYTHON (default .venv/bin/python), OUT (folder for the logs; default a temporary one).
set -uo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
export PYTHONPATH="src${PYTHONPATH:+:$PYTHONPATH}"
SMOKE=0
[[ "${1:-}" == "--cpu-smoke" ]] && SMOKE=1
WORK="${OUT:-$(mktemp -d)}"
mkdir -p "$WORK"
if [[ $SMOKE == 1 ]]; then
  DEV=cpu; STEP_ARGS=(--cpu-smoke); export OMP_NUM_THREADS=1; THREADS=(--threads 1)
else
  DEV=cuda; STEP_ARGS=(); THREADS=()
  "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" \
    || { echo "gpu_check: torch sees no CUDA GPU (use --cpu-smoke on a CPU machine)"; exit 2; }
fi
declare -a ROWS
run() {  # name, time limit (s), command...
  local name=$1 limit=$2; shift 2
  local t0=$SECONDS
  timeout "$limit" "$@" >"$WORK/$name.log" 2>&1
  local rc=$?
  local st=ok; [[ $rc == 0 ]] || st="FAILED (rc $rc)"; [[ $rc == 124 ]] && st="TIMEOUT (${limit} s)"
  [[ $name == predict && $rc == 5 ]] && st="ok (some skips)"  # flose predict: finished, some poses failed
  ROWS+=("$(printf '%-12s %-18s %6d s   %s' "$name" "$st" $((SECONDS - t0)) "$WORK/$name.log")")
}
run pytest-cuda 120 "$PY" -m pytest -p no:cacheprovider -q -m cuda tests/test_device.py
run gpu-step 150 "$PY" -m benchmarks.gpu_step "${STEP_ARGS[@]}" --json "$WORK/gpu_step.json"
run synth 30 "$PY" -m flose.cli --quiet synth --out "$WORK/synth" --scenes 1 --images-per-scene 2 --splits test \
    --width 320 --height 240 --overwrite
run predict 90 "$PY" -m flose.cli predict --dataset "$WORK/synth" --split test --out "$WORK/predict.csv" \
    --device "$DEV" --preset fast --no-resume "${THREADS[@]}"
echo
echo "== gpu_check ($DEV) =="
printf '%-12s %-18s %8s   %s\n' step status time log
printf '%s\n' "${ROWS[@]}"
echo
[[ -f "$WORK/gpu-step.log" ]] && grep -A4 '^phase' "$WORK/gpu-step.log"
grep -h "passed\|skipped\|failed" "$WORK/pytest-cuda.log" | tail -1 | sed 's/^/pytest -m cuda: /'
grep -h "mean seconds per object" "$WORK/predict.log" | sed 's/^/predict: /'
! printf '%s\n' "${ROWS[@]}" | grep -q "FAILED\|TIMEOUT"
