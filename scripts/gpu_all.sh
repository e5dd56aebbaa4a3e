#!/usr/bin/env bash
# Everything the GPU machine has to check, in one call of under 10 minutes, most important
# first (what is written to $OUT comes back even if the call is cut short):
#   1. scripts/gpu_check.sh — build the CUDA extension, tests/ops on the GPU, bench_ops;
#   2. scripts/gpu_train.sh — train the shipped `small` model, bench_train, bench_sample.
# At most 8 files come back: gpu_check's 5 (no ptxas report here) + gpu_train's (2 logs and a
# tarball; with training also the shipped model's config.json + ema.safetensors: then set
# GPU_CHECK_BENCH_S small or fewer files). SKIP_TRAIN=1 skips training.
set -u
cd "$(dirname "$0")/.."
export GPU_CHECK_PTXAS=0 GPU_CHECK_TEST_S=${GPU_CHECK_TEST_S:-150} GPU_CHECK_BENCH_S=${GPU_CHECK_BENCH_S:-110}
export GPU_CHECK_BENCH_ARGS=${GPU_CHECK_BENCH_ARGS:---min-run-time 0.05}
rc=0
bash scripts/gpu_check.sh || rc=1
export BENCH_TRAIN_S=${BENCH_TRAIN_S:-60}
bash scripts/gpu_train.sh "${1:-.carry/deepmimic}" "${2:-90}" || rc=1
exit $rc
