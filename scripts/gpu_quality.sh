#!/usr/bin/env bash
# One GPU call after the shipped model is trained (scripts/gpu_train_shipped.sh): the
# quality grid of docs/QUALITY.md on the trained model, its kf_world ablation, then the
# GPU operator tests and the CUDA wheel check as far as the call's time allows.
#
#     bash scripts/gpu_quality.sh CKPT [ABLATION_CKPT]
#
# CKPT: a checkpoint or run directory (e.g. runs/ship_w1 on the warm machine, or the
# exported .carry/w1). Needs .carry/deepmimic (data + MiniLM caption cache). $OUT gets
# grid.json, ablation.json, summary.txt, tests.log, wheel.log.
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${OUT:-$ROOT/gpu_out}
PY=${PYTHON:-python}
CK=${1:?checkpoint}
AB=${2:-}
DATA=${DATA:-.carry/deepmimic}
mkdir -p "$OUT"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a}
export MAX_JOBS=${MAX_JOBS:-16} DIFFKFC_FORCE_CUDA=1 HF_HUB_OFFLINE=1
S=$OUT/summary.txt
t0=$SECONDS
note() { echo "[$((SECONDS - t0))s] $*" | tee -a "$S"; }
if ! "$PY" -c "import diffkfc.ops as o, sys; sys.exit(0 if o.extension_status()['cuda_kernels'] else 1)" 2>/dev/null; then
  "$PY" setup.py build_ext --inplace >"$OUT/build.log" 2>&1 || { note "build failed"; tail -20 "$OUT/build.log"; }
fi
note "$("$PY" -c 'import torch, diffkfc.ops as o; print(torch.cuda.get_device_name(), torch.__version__, o.extension_status())')"
timeout -s INT "${GRID_S:-260}" "$PY" scripts/quality_grid.py --checkpoint "$CK" --data "$DATA" --out "$OUT/grid.json" \
  --repeats 5 --crops 32 --budget-s "${GRID_BUDGET_S:-200}" >>"$S" 2>&1; note "grid: exit $?"
if [ -n "$AB" ]; then
  timeout -s INT "${ABL_S:-60}" "$PY" scripts/quality_grid.py --checkpoint "$AB" --data "$DATA" --out "$OUT/ablation.json" \
    --rates 0.05 --ddpm-rates "" --repeats 5 --crops 32 >>"$S" 2>&1; note "ablation: exit $?"
fi
timeout -s INT "${TEST_S:-120}" "$PY" -m pytest -q -p no:cacheprovider -n 6 tests/ops -k "not cpu" tests/model/test_gpu.py \
  tests/sampling/test_world_guidance.py tests/sampling/test_graph.py >"$OUT/tests.log" 2>&1; note "tests: $(tail -1 "$OUT/tests.log")"
if [ "${WHEEL:-1}" = 1 ]; then
  timeout -s INT "${WHEEL_S:-170}" bash scripts/gpu_wheel_check.sh -n 6 >"$OUT/wheel.log" 2>&1; note "wheel: exit $?"
  tail -5 "$OUT/wheel.log" | tee -a "$S"
fi
note "done"
