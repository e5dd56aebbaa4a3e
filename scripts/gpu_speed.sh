#!/usr/bin/env bash
# Sampling and training speed on one GPU, fast path against the pure-PyTorch path in the
# same run (issue 16). Expects the CUDA extension built in place (scripts/gpu_check.sh
# first, same warm machine); runs without it too (then "fast" = triton/SDPA only).
#
#     bash scripts/gpu_speed.sh            # ~6 minutes on an H100/H200
#
# Every run uses random (untrained) weights, N = 196, per-row seeds (the user's path).
# In order (most important first; each step has its own time limit, so a slow step
# cannot starve the rest):
#   1. bench_sample paper: DDIM-50, configs paper (kf CFG 2.5 + TG, 2 passes) and
#      paper+text (3 passes), B = 512 and 1: fast (bf16-true, the CUDA default), graph
#      (fast + the loop as one CUDA graph) and reference (pure PyTorch, fp32, eager); the
#      denoiser alone at B = 512 with its kernel table                          (~80 s)
#   2. the compiled path (torch.compile of the denoiser + graph), B = 512      (~70 s)
#      and the fast path with the adds and LayerNorms unfused (DIFFKFC_FUSED_NORM=0;
#      fused is the CUDA default from 8,192 rows)                             (~30 s)
#   3. bench_train paper, batch 64, lengths 40..196: fast (bf16 autocast, eager) and
#      reference (fp32)                                                        (~45 s)
#   4. bench_train paper compiled, batches padded to 32-frame buckets          (~60 s)
#   5. the same with mode reduce-overhead (CUDA graphs per shape)              (~70 s)
#   6. bench_sample paper DDPM-1000, B = 512, paper config, fast               (~50 s)
#   GPU_SPEED_WITH_SMALL=1 adds bench_sample small with run_jobs on 256 text-only jobs and
#   bench_train small.
# Results in $OUT: gpu_speed.log (everything printed) and gpu_speed.tar.gz (one JSON per
# step + per-step logs): two files.
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
FINAL=${OUT:-$ROOT/gpu_out}
WORK=/tmp/gpu_speed
PY=${PYTHON:-python}
mkdir -p "$WORK" "$FINAL"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
LOG="$FINAL/gpu_speed.log"
: >"$LOG"
FAILED=0
T0=$(date +%s)
# sizes (override for a CPU smoke run: GPU_SPEED_PAPER=tiny GPU_SPEED_SMALL=tiny GPU_SPEED_BATCH=2
# GPU_SPEED_LENGTH=30 GPU_SPEED_TRAIN_BATCH=4 bash scripts/gpu_speed.sh)
PAPER=${GPU_SPEED_PAPER:-paper} SMALL=${GPU_SPEED_SMALL:-small} BIG=${GPU_SPEED_BATCH:-512}
LEN=${GPU_SPEED_LENGTH:-196} TRAIN_B=${GPU_SPEED_TRAIN_BATCH:-64}

step() {  # step NAME LIMIT_S CMD...
  local name=$1 limit=$2
  shift 2
  local t=$(date +%s)
  echo "=== $name (limit ${limit}s) ===" | tee -a "$LOG"
  timeout "$limit" "$@" >"$WORK/$name.log" 2>&1
  local rc=$?
  cat "$WORK/$name.log" >>"$LOG"
  echo "=== $name: rc=$rc, $(( $(date +%s) - t )) s ===" | tee -a "$LOG"
  [ $rc -eq 0 ] || FAILED=1
}

{
  nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,power.limit --format=csv 2>/dev/null || true
  "$PY" -c "import torch, diffkfc.ops as o; print('torch', torch.__version__, o.extension_status(), o.available_backends('cuda'))" 2>&1 || true
} | tee -a "$LOG"

step sample_paper 120 "$PY" benchmarks/bench_sample.py --presets $PAPER --batch $BIG,1 --reference-batches $BIG \
  --length $LEN --samplers ddim50 --configs paper,paper+text --paths fast,graph,reference --precisions bf16-true \
  --profile --budget-s 100 --json "$WORK/sample_paper.json"
step sample_paper_compiled 100 "$PY" benchmarks/bench_sample.py --presets $PAPER --batch $BIG --length $LEN \
  --samplers ddim50 --configs paper,paper+text --paths compiled --precisions bf16-true --budget-s 80 \
  --json "$WORK/sample_paper_compiled.json"
step sample_paper_unfused_norm 60 env DIFFKFC_FUSED_NORM=0 "$PY" benchmarks/bench_sample.py --presets $PAPER --batch $BIG \
  --length $LEN --samplers ddim50 --configs paper --paths fast --precisions bf16-true --profile --budget-s 40 \
  --json "$WORK/sample_paper_unfused_norm.json"
step train_paper 60 "$PY" benchmarks/bench_train.py --preset $PAPER --batch-size $TRAIN_B --steps 20 --paths fast,reference \
  --json "$WORK/train_paper.json"
step train_paper_compiled 80 "$PY" benchmarks/bench_train.py --preset $PAPER --batch-size $TRAIN_B --steps 20 --paths fast \
  --compile --length-bucket 32 --json "$WORK/train_paper_compiled.json"
step train_paper_graphs 90 "$PY" benchmarks/bench_train.py --preset $PAPER --batch-size $TRAIN_B --steps 20 --paths fast \
  --compile --compile-mode reduce-overhead --length-bucket 32 --json "$WORK/train_paper_graphs.json"
step sample_paper_ddpm 100 "$PY" benchmarks/bench_sample.py --presets $PAPER --batch $BIG --length $LEN --samplers ddpm1000 \
  --configs paper --paths fast --precisions bf16-true --json "$WORK/sample_paper_ddpm.json"
if [ "${GPU_SPEED_WITH_SMALL:-0}" = 1 ]; then
  step sample_small 60 "$PY" benchmarks/bench_sample.py --presets $SMALL --batch $BIG,1 --length $LEN --samplers ddim50 \
    --configs paper,paper+text --paths fast,graph,reference --precisions bf16-true --jobs 256 --budget-s 45 \
    --json "$WORK/sample_small.json"
  step train_small 40 "$PY" benchmarks/bench_train.py --preset $SMALL --batch-size $TRAIN_B --steps 20 --paths fast,reference \
    --json "$WORK/train_small.json"
fi

tar -czf "$FINAL/gpu_speed.tar.gz" -C "$WORK" . 2>/dev/null || true
echo
echo "=== summary (total $(( $(date +%s) - T0 )) s) ==="
"$PY" - "$WORK" <<'EOF' 2>&1 | tee -a "$LOG"
import json, sys, pathlib
work = pathlib.Path(sys.argv[1])
for name in ("sample_paper", "sample_paper_compiled", "sample_paper_unfused_norm", "sample_small", "sample_paper_ddpm"):
    f = work / f"{name}.json"
    if not f.is_file():
        print(f"{name}: no result"); continue
    d = json.loads(f.read_text())
    print(f"{name}: {d['device']}, matmul {d['matmul']['tflops']:.0f} TFLOP/s ({d['matmul']['dtype']})")
    for r in d["rows"]:
        print(f"  {r['preset']:>5} B={r['batch']:<4} {r['sampler']:>8} {r['config']:>10} {r['path']:>9} {r['precision']:>9}"
              f" {r['ms_per_motion']:9.2f} ms/motion  loop {100 * r['loop_fraction_of_matmul']:5.1f} % of matmul")
    for r in d.get("ratios", []):
        print(f"  ratio reference/{r.get('path', 'fast')} {r['preset']} B={r['batch']} {r['sampler']} {r['config']}: {r['ratio']:.2f}x")
    for r in d.get("denoiser", []):
        print(f"  denoiser alone {r['preset']} {r['config']} rows={r['rows']} {r['precision']}: {r['ms']:.2f} ms, "
              f"{100 * r['fraction_of_matmul']:.1f} % of matmul")
    for r in d.get("jobs", []):
        print(f"  run_jobs {r['preset']} {r['jobs']} jobs: {r['motions_per_s']:.1f} motions/s")
    if d.get("skipped"):
        print(f"  skipped: {d['skipped']}")
for name in ("train_paper", "train_paper_compiled", "train_paper_graphs", "train_small"):
    f = work / f"{name}.json"
    if not f.is_file():
        print(f"{name}: no result"); continue
    d = json.loads(f.read_text())
    for r in d["results"]:
        print(f"{name}: {r['path']:>9} {r['precision']} {r.get('compile_mode') or ''} {r['ms_per_step']:.1f} ms/step {r['samples_per_s']:.0f} samples/s "
              f"{100 * r.get('fraction_of_matmul', 0):.1f} % of matmul, peak {r['peak_memory_mib']:.0f} MiB")
    if d.get("ratio_reference_over_fast"):
        print(f"{name}: reference/fast = {d['ratio_reference_over_fast']:.2f}x")
EOF
exit $FAILED
