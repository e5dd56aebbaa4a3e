#!/usr/bin/env bash
# Where the GPU time goes (issue 16), in one device call of ~8 minutes: builds the CUDA
# extension, runs the CUDA-graph and model GPU tests, then
#   1. bench_sample paper, DDIM-50, B = 512 and 1: fast / graph / reference paths at both bf16
#      flavours (autocast, bf16-true), with the kernel table of one denoiser call each;
#   2. bench_sample paper, the compiled path (torch.compile + graph), bf16-true;
#   3. bench_train paper with its kernel table; the same with the Eq. 3 loss only, and with
#      the Triton operator backend (what the kinematic terms and the DMA backend cost);
#   4. bench_train small with its kernel table.
# Every step has its own time limit. $OUT gets profile.log and profile.tar.gz (the JSONs).
#
#     bash scripts/gpu_profile.sh
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
FINAL=${OUT:-$ROOT/gpu_out}
WORK=/tmp/gpu_profile
PY=${PYTHON:-python}
mkdir -p "$WORK" "$FINAL"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a}
export MAX_JOBS=${MAX_JOBS:-16} DIFFKFC_FORCE_CUDA=1
LOG="$FINAL/profile.log"
: >"$LOG"
step() {  # step NAME LIMIT_S CMD...
  local name=$1 limit=$2 t=$SECONDS
  shift 2
  echo "=== $name (limit ${limit}s): $*" | tee -a "$LOG"
  timeout "$limit" "$@" >"$WORK/$name.log" 2>&1
  local rc=$?
  cat "$WORK/$name.log" >>"$LOG"
  echo "=== $name: rc=$rc, $((SECONDS - t)) s" | tee -a "$LOG"
}
if ! "$PY" -c "import diffkfc.ops as o, sys; sys.exit(0 if o.extension_status()['cuda_kernels'] else 1)" 2>/dev/null; then
  step build 120 "$PY" setup.py build_ext --inplace
fi
step tests 90 "$PY" -m pytest -q -p no:cacheprovider -n 4 tests/sampling/test_graph.py tests/model/test_gpu.py
tail -n 3 "$WORK/tests.log"
B=${PROFILE_BATCH:-512}
step sample 170 "$PY" benchmarks/bench_sample.py --presets paper --batch $B,1 --reference-batches $B --samplers ddim50 \
  --configs paper,paper+text --paths fast,graph,reference --precisions bf16,bf16-true --profile --budget-s 150 \
  --json "$WORK/sample.json"
step sample_compiled 150 "$PY" benchmarks/bench_sample.py --presets paper --batch $B,1 --samplers ddim50 \
  --configs paper --paths compiled --precisions bf16-true --profile --budget-s 120 --json "$WORK/sample_compiled.json"
step train 60 "$PY" benchmarks/bench_train.py --preset paper --batch-size 64 --steps 10 --paths fast --profile 2 \
  --json "$WORK/train.json"
step train_simple 40 "$PY" benchmarks/bench_train.py --preset paper --batch-size 64 --steps 10 --paths fast --loss simple \
  --json "$WORK/train_simple.json"
step train_triton 40 "$PY" benchmarks/bench_train.py --preset paper --batch-size 64 --steps 10 --paths fast --backend triton \
  --json "$WORK/train_triton.json"
step train_small 40 "$PY" benchmarks/bench_train.py --preset small --batch-size 64 --steps 10 --paths fast --profile 2 \
  --json "$WORK/train_small.json"
tar -czf "$FINAL/profile.tar.gz" -C "$WORK" . 2>/dev/null || true
grep -hE "ms/motion|ms/call|ms_per_step|^paper|^small|fast path" "$WORK"/*.log | head -80
