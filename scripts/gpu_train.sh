#!/usr/bin/env bash
# Second GPU step (after scripts/gpu_check.sh built the extension in place on the same
# warm machine, or builds it here): train the `small` model shipped with the package on
# the embedded DeepMimic data, and measure training / sampling throughput.
#
#     bash scripts/gpu_train.sh [DATA_DIR] [TRAIN_SECONDS]
#
# DATA_DIR: a converted DeepMimic directory with its text_cache.safetensors (default
# .carry/deepmimic; build it on the CPU machine with `diffkfc convert deepmimic --out
# .carry/deepmimic` and carry it). Results in $OUT: train.log, log.jsonl, pretrained
# config.json + ema.safetensors (fp16), and train_results.tar.gz (train.log, log.jsonl,
# bench_train*.json/.log, bench_sample.json/.log).
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
FINAL=${OUT:-$ROOT/gpu_out}
OUT=/tmp/gpu_train_logs  # packed into $FINAL/train_results.tar.gz at the end (few files come back)
DATA=${1:-.carry/deepmimic}
SECS=${2:-150}
PY=${PYTHON:-python}
mkdir -p "$OUT" "$FINAL"
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a}
export MAX_JOBS=${MAX_JOBS:-16} DIFFKFC_FORCE_CUDA=1
FAILED=0

if ! "$PY" -c "import diffkfc.ops as o, sys; sys.exit(0 if o.extension_status()['cuda_kernels'] else 1)" 2>/dev/null; then
  "$PY" setup.py build_ext --inplace >"$OUT/build.log" 2>&1 || { echo "build failed"; tail -30 "$OUT/build.log"; FAILED=1; }
fi
"$PY" -c "import diffkfc.ops as o; print(o.extension_status(), o.available_backends('cuda'))"

# Train for SECS seconds worth of steps: measure steps/s first with the benchmark.
timeout ${BENCH_TRAIN_S:-90} "$PY" benchmarks/bench_train.py --preset small --batch-size 64 --data "$DATA" --steps 30 \
  --json "$OUT/bench_train_small.json" >"$OUT/bench_train.log" 2>&1 || FAILED=1
timeout ${BENCH_TRAIN_S:-90} "$PY" benchmarks/bench_train.py --preset paper --batch-size 64 --steps 20 \
  --json "$OUT/bench_train_paper.json" >>"$OUT/bench_train.log" 2>&1 || FAILED=1
cp "$OUT/bench_train.log" "$FINAL/bench_train.log"  # comes back even if the call is cut short
tail -20 "$OUT/bench_train.log"
if [ "${SKIP_TRAIN:-0}" != 1 ]; then
SPS=$("$PY" -c "import json; d=json.load(open('$OUT/bench_train_small.json')); print(d['results'][0]['steps_per_s'])" 2>/dev/null || echo 10)
STEPS=$("$PY" -c "print(max(200, int(float('$SPS') * $SECS)))")
echo "training small for $STEPS steps (measured ${SPS} steps/s)"
timeout $((SECS + 60)) "$PY" -m diffkfc train --data "$DATA" --preset small --batch-size 64 --max-steps "$STEPS" \
  --save-every "$STEPS" --log-every 100 --out /tmp/run_small >"$OUT/train.log" 2>&1 || FAILED=1
tail -5 "$OUT/train.log"
cp /tmp/run_small/log.jsonl "$OUT/log.jsonl" 2>/dev/null
CK=$(ls -d /tmp/run_small/checkpoints/step-* 2>/dev/null | tail -1)
if [ -n "$CK" ]; then
  "$PY" scripts/export_pretrained.py "$CK" "$FINAL" --fp16 --model-id diffkfc-deepmimic-small \
    --note "small preset, diffkfc train on the embedded DeepMimic data ($STEPS steps, GPU)" || FAILED=1
fi
fi  # SKIP_TRAIN

timeout ${BENCH_SAMPLE_S:-100} "$PY" benchmarks/bench_sample.py --preset small --batch 1,64,512 --json "$OUT/bench_sample.json" \
  >"$OUT/bench_sample.log" 2>&1 || FAILED=1
cp "$OUT/bench_sample.log" "$FINAL/bench_sample.log"
tail -25 "$OUT/bench_sample.log"
tar -czf "$FINAL/train_results.tar.gz" -C "$OUT" .
exit $FAILED
