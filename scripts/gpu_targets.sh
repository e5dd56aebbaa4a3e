#!/usr/bin/env bash
# Issue 16's targets on one GPU, in parts that each fit one 600 s device call; several parts
# may run in one call, one after the other (`gpu_targets.sh train compiled`; one build):
#
#     bash scripts/gpu_targets.sh kernels    # build; GPU tests of the kernels, the fused
#                                            # LayerNorm, the graph sampler; kernel targets
#                                            # (bench_ops --suite target) and a kernel profile
#     bash scripts/gpu_targets.sh sample     # sampling, paper preset, B 512 and 1: the default
#                                            # path, CUDA graphs, DIFFKFC_FUSED_NORM=0, reference
#     bash scripts/gpu_targets.sh sample_triton_blocks  # B 512 with the later DMA blocks forced onto triton
#     bash scripts/gpu_targets.sh sample1    # batch 1: recorded and compiled loops (paper guidance, with
#                                            # placed keyframes (world guidance), text CFG), a kernel profile,
#                                            # the recorded loop with the fused add + LayerNorm
#                                            # (sample1_autotune: compiled with GEMM autotuning)
#     bash scripts/gpu_targets.sh train      # training step, eager: fast and reference
#     bash scripts/gpu_targets.sh train_wide # the same with the global DMA block on triton / cuda
#     bash scripts/gpu_targets.sh compiled   # training step, the whole loss compiled (length
#                                            # buckets of 32; the global block on dense SDPA);
#                                            # compiled_wide: on triton, then on cuda;
#                                            # compiled_triton: every DMA block on Triton
#     bash scripts/gpu_targets.sh graphs     # the same with reduce-overhead (CUDA graphs); graphs_cdt: with
#                                            # coordinate-descent tuning of the generated kernels;
#                                            # graphs_triton: every DMA block on Triton;
#                                            # graphs_grouped: on length-grouped batches;
#                                            # graphs_step: the whole step as one graph (--step-graphs)
#     bash scripts/gpu_targets.sh report     # sampling GPU tests; B 512 paper / small with the reference and run_jobs; DDPM-1000
#     bash scripts/gpu_targets.sh jobs       # run_jobs on 512 text-only jobs under cProfile
#     bash scripts/gpu_targets.sh train_knobs  # the grouped step-graph training step: default, then CDT
#                                              # (train_knobs_combo: then Inductor's combo kernels)
#     bash scripts/gpu_targets.sh train_cli  # `diffkfc train` with CUDA graphs on the carried data, then --resume
#                                            # (train_cli_graphs: with --step-graphs on grouped batches)
#     bash scripts/gpu_targets.sh train_cli_workers  # the same with --num-workers 0 and 2
#     bash scripts/gpu_targets.sh train_cli_static   # the same with a static graph per length, compiled ahead
#                                                    # by $COMPILE_WORKERS processes (--compile-workers)
#     bash scripts/gpu_targets.sh combo      # the same with Inductor's combo kernels
#     bash scripts/gpu_targets.sh check      # the kernels' cuda tests and timings (~2 min)
#     bash scripts/gpu_targets.sh verify     # the shortest useful call: the cuda kernels' op tests
#     bash scripts/gpu_targets.sh sampling_tests  # the graph sampler's and world guidance's GPU tests
#     bash scripts/gpu_targets.sh world      # one world-guidance correction at batch 1: calls, times, kernels
#                                            # (world_b8: batch 8, dense against factored)
#     bash scripts/gpu_targets.sh sdpa       # batch 1 and 512, recorded: the decoder's SDPA kernels
#     bash scripts/gpu_targets.sh dct_few    # the DCT target: the lean (default), tile and 4-coefficient kernels
#     bash scripts/gpu_targets.sh ncu_dct    # Nsight Compute sections of the DCT tile kernel at the target shape
#     bash scripts/gpu_targets.sh tune       # candidate tiles of the Triton DMA kernels
#     bash scripts/gpu_targets.sh attention  # Triton GPU tests, tiles with / without keys ahead, training attention
#     bash scripts/gpu_targets.sh train_attention  # the triton attention op's model tests and op timings (4 / 8 draws)
#     bash scripts/gpu_targets.sh train_grouped    # the target's training step with $TRAIN_KNOBS / $TRAIN_ARGS, a profile
#     bash scripts/gpu_targets.sh layer_attention  # the Triton attention's GPU tests; decoder layers on cuDNN / triton_op / opaque
#     bash scripts/gpu_targets.sh dropout_quick    # the hash dropout's and prefetch's GPU tests; layers with Philox / hash
#                                                  # dropout ($LAYER_VARIANTS, e.g. triton_opaque:0:0:hash)
#     bash scripts/gpu_targets.sh dropout_tests    # those GPU tests alone (e.g. `dropout_tests train_dropout`)
#     bash scripts/gpu_targets.sh train_dropout    # the training step, each of $TRAIN_VARIANTS (Philox / hash dropout,
#                                                  # static shapes, the opaque triton attention, Inductor's combo kernels)
#     bash scripts/gpu_targets.sh train_attn_sdpa  # the training step, decoder attention on SDPA (then train_attn_triton)
#     bash scripts/gpu_targets.sh dkdv_skip  # the dk / dv kernel skipping keyless queries: tests, timings
#     bash scripts/gpu_targets.sh bwd_sparse # the SPARSE backward kernels (the default): tests, timings at 5-100 % valid
#     bash scripts/gpu_targets.sh fwd_sparse # the SPARSE forward kernel (the default): tests, timings, a profile
#
# Random (untrained) weights, N = 196, per-row seeds; every benchmark runs its pure-PyTorch
# path in the same run where it reports a ratio. Logs go to $OUT: targets_<part>.log (all
# printed) and targets_<part>.tar.gz (one JSON and one log per step).
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PARTS=${*:-kernels}
PART=${PARTS// /-}  # the device tool brings back no file whose name has a "+"
FINAL=${OUT:-$ROOT/gpu_out}
WORK=/tmp/gpu_targets_$PART
PY=${PYTHON:-python}
mkdir -p "$WORK" "$FINAL"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a} MAX_JOBS=${MAX_JOBS:-16} DIFFKFC_FORCE_CUDA=1
LOG="$FINAL/targets_$PART.log"
LIVE="$FINAL/targets_$PART.live"  # removed at the end: LOG then holds it all
: >"$LOG"
: >"$LIVE"
FAILED=0

step() {  # step NAME LIMIT_S CMD...
  local name=$1 limit=$2
  shift 2
  local t=$(date +%s)
  echo "=== $name (limit ${limit}s): $*" | tee -a "$LOG"
  # the output also goes to $LIVE as it comes (a line a time, the step's name first): a call that runs past
  # its limit is killed before the logs are gathered, but brings back what is under $OUT
  timeout --signal=INT --kill-after=15 "$limit" "$@" 2>&1 | tee "$WORK/$name.log" | sed -u "s/^/[$name] /" >>"$LIVE"
  local rc=${PIPESTATUS[0]}
  cat "$WORK/$name.log" >>"$LOG"
  echo "=== $name: rc=$rc, $(( $(date +%s) - t )) s" | tee -a "$LOG"
  [ $rc -eq 0 ] || FAILED=1
}

nvidia-smi --query-gpu=name,memory.total,clocks.max.sm --format=csv 2>&1 | tee -a "$LOG"
# Inductor's compile cache across machines (a fresh machine compiles each variant of the step for
# ~250 s): INDUCTOR_CACHE_IN=.carry/inductor_cache.tar.gz (carried) is unpacked into the cache folder
# first; INDUCTOR_CACHE_OUT=1 packs the folder into $OUT at the end where it fits what comes back
# (16 MiB). The cache's keys hold the graph, the settings, torch's version and the card's name, so a
# changed model or another card misses rather than reusing a wrong kernel.
CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/torchinductor_$(whoami)}
if [ -n "${INDUCTOR_CACHE_IN:-}" ]; then
  if [ -f "$INDUCTOR_CACHE_IN" ]; then
    mkdir -p "$CACHE_DIR" && tar -xzf "$INDUCTOR_CACHE_IN" -C "$CACHE_DIR" \
      && echo "inductor cache: unpacked $INDUCTOR_CACHE_IN ($(du -sh "$CACHE_DIR" | cut -f1)) into $CACHE_DIR" | tee -a "$LOG"
  else
    echo "inductor cache: $INDUCTOR_CACHE_IN not found (carry it); compiling from scratch" | tee -a "$LOG"
  fi
fi
# SKIP_BUILD=1: parts that need no CUDA extension (the Triton / Inductor layers, the hash dropout)
[ "${SKIP_BUILD:-0}" = 1 ] || step build 300 "$PY" setup.py build_ext --inplace
"$PY" -c "import torch, diffkfc.ops as o; print('torch', torch.__version__, o.extension_status(), o.available_backends('cuda'))" 2>&1 | tee -a "$LOG"

S="benchmarks/bench_sample.py --presets paper --length 196 --samplers ddim50 --precisions bf16-true"
T="benchmarks/bench_train.py --preset paper --batch-size 64 --steps ${TRAIN_STEPS:-60}"
DROPOUT_TESTS="tests/model/test_dropout.py tests/train/test_prefetch.py"  # the hash dropout's and the prefetch's
for P in $PARTS; do
case "$P" in
  kernels)
    step tests 220 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dct.py tests/ops/test_dma.py \
      tests/sampling/test_graph.py tests/model/test_gpu.py tests/model/test_fused_norm.py
    step ops 120 "$PY" benchmarks/bench_ops.py --suite target --dtypes bfloat16 --no-flex --min-run-time 0.1 \
      --json "$WORK/ops.json"
    step profile_w2 40 "$PY" benchmarks/profile_ops.py --shape 128,8,196,64 --dtype bfloat16 --window 2 --rows 12
    ;;
  check)  # one short call: the kernels' GPU tests (cuda, the graph sampler) and their timings
    step tests 150 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dct.py tests/ops/test_dma.py \
      tests/ops/test_dma_cuda_local.py tests/model/test_fused_norm.py tests/model/test_gpu.py \
      tests/ops/test_dct_cuda_early.py tests/sampling/test_graph.py tests/sampling/test_world_linear.py \
      tests/train/test_step_sync.py -k "not triton"
    # the Triton kernels on the GPU (key bias and BAND since 2026-12-17, third session)
    step tests_triton 100 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_triton.py tests/ops/test_dma.py \
      -k "triton"
    step ops 90 "$PY" benchmarks/bench_ops.py --suite target --dtypes bfloat16 --no-flex --min-run-time 0.05 \
      --json "$WORK/ops.json"
    # the DCT kernel with its zero rows written before the window loads (opt-in until measured)
    step ops_dct_early 40 env DIFFKFC_CUDA_DCT_EARLY=1 "$PY" benchmarks/bench_ops.py --suite target --no-attention \
      --min-run-time 0.05 --json "$WORK/ops_dct_early.json"
    ;;
  changed)  # the GPU tests of the kernels changed on 2026-12-17 (third session): the DCT's early zero rows, the Triton DMA
    step tests_changed 120 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dct_cuda_early.py \
      tests/ops/test_triton.py tests/ops/test_dma.py tests/ops/test_dma_cuda_local.py -k "triton or early or overlap"
    ;;
  ops)  # the kernel targets (bench_ops --suite target), and the DCT with its early zero rows
    step ops 90 "$PY" benchmarks/bench_ops.py --suite target --dtypes bfloat16 --no-flex --min-run-time 0.05 \
      --json "$WORK/ops.json"
    step ops_dct_early 40 env DIFFKFC_CUDA_DCT_EARLY=1 "$PY" benchmarks/bench_ops.py --suite target --no-attention \
      --min-run-time 0.05 --json "$WORK/ops_dct_early.json"
    # the LOCAL dq kernel with its first key tile overlapped (opt-in until measured)
    step ops_dq_overlap 60 env DIFFKFC_CUDA_DQ_OVERLAP=1 "$PY" benchmarks/bench_ops.py --suite target --no-dct \
      --dtypes bfloat16 --no-flex --min-run-time 0.05 --json "$WORK/ops_dq_overlap.json"
    ;;
  dkdv_skip)  # the dk / dv kernel that skips the query rows with no key (DIFFKFC_CUDA_DKDV_SKIP=1, opt-in): its GPU
    # tests (bit for bit against the default), then the DMA targets with and without it
    step dkdv_skip_tests 120 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dma_cuda_local.py -k dkdv
    step ops_dkdv_default 60 "$PY" benchmarks/bench_ops.py --suite target --no-dct --dtypes bfloat16 --no-flex \
      --min-run-time 0.05 --json "$WORK/ops_dkdv_default.json"
    step ops_dkdv_skip 60 env DIFFKFC_CUDA_DKDV_SKIP=1 "$PY" benchmarks/bench_ops.py --suite target --no-dct \
      --dtypes bfloat16 --no-flex --min-run-time 0.05 --json "$WORK/ops_dkdv_skip.json"
    ;;
  bwd_sparse)  # the SPARSE backward kernels (the default since 2026-12-22; DIFFKFC_CUDA_BWD_SPARSE=0 turns them off):
    # whole-row compaction, blocks without work only zero-fill; their GPU tests (bit for bit against the tile kernels),
    # then the narrow windows at 5 / 50 / 100 % valid with and without them, and a kernel profile
    step bwd_sparse_tests 150 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dma_cuda_local.py -k sparse
    for V in 0 1; do
      step "ops_sparse$V" 90 env DIFFKFC_CUDA_BWD_SPARSE=$V "$PY" benchmarks/bench_ops.py --suite narrow --no-dct \
        --dtypes bfloat16 --no-flex --min-run-time 0.05 --json "$WORK/ops_sparse$V.json"
    done
    step profile_sparse_w2 60 env DIFFKFC_CUDA_BWD_SPARSE=1 "$PY" benchmarks/profile_ops.py --shape 128,8,196,64 \
      --dtype bfloat16 --window 2 --backend cuda --rows 8
    ;;
  fwd_sparse)  # the SPARSE forward kernel (the default since 2026-12-23; DIFFKFC_CUDA_FWD_SPARSE=0 off): its GPU tests (bit for bit against
    # the default), then the DMA targets and the narrow windows with and without it, and a kernel profile
    step fwd_sparse_tests 150 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dma_cuda_local.py -k sparse_forward
    for V in 0 1; do
      step "ops_fwd_sparse$V" 90 env DIFFKFC_CUDA_FWD_SPARSE=$V "$PY" benchmarks/bench_ops.py --suite narrow --no-dct \
        --dtypes bfloat16 --no-flex --min-run-time 0.05 --json "$WORK/ops_fwd_sparse$V.json"
    done
    step profile_fwd_sparse_w8 60 env DIFFKFC_CUDA_FWD_SPARSE=1 "$PY" benchmarks/profile_ops.py --shape 128,8,196,64 \
      --dtype bfloat16 --window 8 --backend cuda --rows 8
    ;;
  dct_few)  # the DCT target: the lean tile kernel (the default since 2026-12-17: 0.092 ms GPU at B 512 on an H200),
    # the tile kernel (DIFFKFC_CUDA_DCT_LEAN=0: 0.150) and its 4-coefficient form (DIFFKFC_CUDA_DCT_FEW=1: 0.101);
    # their GPU tests are tests/ops/test_dct_cuda_early.py (dct_tests, gpu_check.sh, check)
    step ops_dct 40 "$PY" benchmarks/bench_ops.py --suite target --no-attention --min-run-time 0.05 \
      --json "$WORK/ops_dct.json"
    step ops_dct_tile 40 env DIFFKFC_CUDA_DCT_LEAN=0 "$PY" benchmarks/bench_ops.py --suite target --no-attention \
      --min-run-time 0.05 --json "$WORK/ops_dct_tile.json"
    step ops_dct_few 40 env DIFFKFC_CUDA_DCT_LEAN=0 DIFFKFC_CUDA_DCT_FEW=1 "$PY" benchmarks/bench_ops.py --suite target \
      --no-attention --min-run-time 0.05 --json "$WORK/ops_dct_few.json"
    ;;
  ncu_dct)  # Nsight Compute's view of the DCT tile kernel at the target shape (B 512, N 196, D 263, K 10, hw 5,
    # m 4, fp32): throughput, memory, occupancy and warp stall reasons, for the default and the lean kernel
    cat >"$WORK/dct_once.py" <<'PYEOF'
import torch, diffkfc.ops as ops
g = torch.Generator(device="cuda").manual_seed(0)
B, N, D, K = 512, 196, 263, 10
x = torch.randn(B, N, D, device="cuda", generator=g)
key_idx = torch.stack([torch.randperm(N, device="cuda", generator=g)[:K] for _ in range(B)])
key_val = torch.randn(B, K, D, device="cuda", generator=g)
lengths = torch.full((B,), N, device="cuda", dtype=torch.long)
for _ in range(4):
    ops.dct_smoothness(x, key_idx, key_val, 5, 4, lengths)
torch.cuda.synchronize()
PYEOF
    for V in default lean; do
      step "ncu_dct_$V" 120 env DIFFKFC_CUDA_DCT_LEAN=$([ $V = lean ] && echo 1 || echo 0) \
        ncu --clock-control none -k "regex:dct_(tile|lean)" --launch-skip 2 --launch-count 1 --set detailed \
        --section WarpStateStats --section SchedulerStats --section SourceCounters "$PY" "$WORK/dct_once.py"
    done
    ;;
  variants)  # the two opt-in kernel variants alone (the default path's timings come from gpu_check.sh's bench)
    step ops_dct_early 40 env DIFFKFC_CUDA_DCT_EARLY=1 "$PY" benchmarks/bench_ops.py --suite target --no-attention \
      --min-run-time 0.05 --json "$WORK/ops_dct_early.json"
    step ops_dq_overlap 60 env DIFFKFC_CUDA_DQ_OVERLAP=1 "$PY" benchmarks/bench_ops.py --suite target --no-dct \
      --dtypes bfloat16 --no-flex --min-run-time 0.05 --json "$WORK/ops_dq_overlap.json"
    ;;
  sample1_short)  # batch 1, recorded and compiled loops, no profile
    step sample1 160 "$PY" $S --batch 1 --configs paper,paper+world,paper+text --paths graph,compiled \
      --budget-s 120 --json "$WORK/sample1.json"
    ;;
  world)  # one world-guidance correction (batch 1, the normal matrix itself, then factored): its
          # ATen calls, eager and graph-replayed time, and its kernels (benchmarks/profile_world.py)
    step world_b1 60 "$PY" benchmarks/profile_world.py --batch 1
    step world_b1_factored 60 "$PY" benchmarks/profile_world.py --batch 1 --dense off
    ;;
  world_b8)  # the same at batch 8, the normal matrix itself (past NORMAL_MATRIX_MAX) against factored
    step world_b8_dense 60 "$PY" benchmarks/profile_world.py --batch 8 --dense on --rows 10
    step world_b8_factored 60 "$PY" benchmarks/profile_world.py --batch 8 --dense off --rows 10
    ;;
  report)  # what a user's report needs: the graph sampler's GPU tests (the fast path against the pure-PyTorch one),
    # then sampling at B 512 (per-row seeds, recorded, the reference in the same run, run_jobs) for paper and small,
    # and DDPM-1000 at B 512
    step sampling_tests 150 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/sampling/test_graph.py \
      tests/sampling/test_world_linear.py tests/sampling/test_world_guidance.py
    step report_ddim50 200 "$PY" benchmarks/bench_sample.py --presets paper,small --length 196 --samplers ddim50 \
      --precisions bf16-true --batch 512 --configs paper --paths graph,reference --jobs 512 --budget-s 150 \
      --json "$WORK/report_ddim50.json"
    step report_ddpm1000 150 "$PY" benchmarks/bench_sample.py --presets paper --length 196 --samplers ddpm1000 \
      --precisions bf16-true --batch 512 --configs paper --paths graph --json "$WORK/report_ddpm1000.json"
    ;;
  jobs)  # run_jobs at B 512 on 512 text-only jobs of 40-196 frames (7 batch shapes), npz: the bench under cProfile, to
    # see where a batch's ~2.5 s went (2026-12-23, before the writer's zlib and fsyncs were dropped); then npz + BVH
    # with the automatic writers (processes on this machine's cores)
    step jobs_profile 200 "$PY" -m cProfile -s cumulative benchmarks/bench_sample.py --presets paper --length 196 \
      --samplers ddim50 --precisions bf16-true --batch 512 --configs paper --paths graph --jobs 512 \
      --json "$WORK/jobs.json"
    step jobs_bvh 200 "$PY" benchmarks/bench_sample.py --presets paper --length 196 --samplers ddim50 \
      --precisions bf16-true --batch 1 --configs paper --paths graph --jobs 512 --jobs-formats npz,bvh \
      --json "$WORK/jobs_bvh.json"
    step write_bench 120 "$PY" benchmarks/bench_write.py --motions 256 --formats npz,bvh --writers 1,8 \
      --json "$WORK/write_bench.json"
    ;;
  sampling_tests)  # the graph sampler's and the world guidance's GPU tests (~1 min)
    step sampling_tests 120 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/sampling/test_graph.py \
      tests/sampling/test_world_linear.py tests/sampling/test_world_guidance.py tests/train/test_step_sync.py
    ;;
  dct_tests)  # the CUDA DCT kernels' GPU tests: every variant bit for bit against the default, and the reference
    step dct_tests 90 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dct_cuda_early.py tests/ops/test_dct.py \
      -k "cuda or few or early or lean"
    ;;
  profile_dkdv_skip)  # the same per-kernel times for cuda with the dk / dv kernel that skips keyless queries
    for W in 2 8; do
      step "profile_dkdv_skip_w$W" 60 env DIFFKFC_CUDA_DKDV_SKIP=1 "$PY" benchmarks/profile_ops.py \
        --shape 128,8,196,64 --dtype bfloat16 --window $W --backend cuda --rows 8
    done
    ;;
  profile_dma)  # per-kernel GPU time of the DMA forward + backward at the target shape (compaction, forward,
    # dq + delta, dk / dv), windows 2 and 8, cuda and triton (benchmarks/profile_ops.py)
    for W in 2 8; do
      for BK in cuda triton; do
        step "profile_dma_${BK}_w$W" 60 "$PY" benchmarks/profile_ops.py --shape 128,8,196,64 --dtype bfloat16 \
          --window $W --backend $BK --rows 8
      done
    done
    ;;
  verify)  # the least a short call must bring: the compiled kernels' op tests (LOCAL included)
    step tests 120 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dct.py tests/ops/test_dma.py \
      tests/ops/test_dma_cuda_local.py -k "not triton"
    ;;
  sample)
    step sample 140 "$PY" $S --batch 512,1 --reference-batches 512 --configs paper,paper+text,paper+world \
      --paths fast,graph,reference --profile --budget-s 120 --json "$WORK/sample.json"
    step sample_unfused 80 env DIFFKFC_FUSED_NORM=0 "$PY" $S --batch 512,1 --configs paper,paper+text \
      --paths fast,graph --budget-s 60 --json "$WORK/sample_unfused.json"
    ;;
  sample_triton_blocks)  # B 512, paper guidance, recorded: the encoder's later narrow DMA blocks (dense once the
    # keyframes are dilated) forced onto triton from block K (bench_sample --triton-from-block), against the automatic
    # choice (cuda for every narrow block), all in one call
    step sample_auto 90 "$PY" $S --batch 512 --configs paper,paper+text --paths graph --json "$WORK/sample_auto.json"
    for K in 2 3 4; do
      step "sample_triton_from_$K" 90 "$PY" $S --batch 512 --configs paper,paper+text --paths graph \
        --triton-from-block $K --json "$WORK/sample_triton_from_$K.json"
    done
    ;;
  sample_fwd_sparse)  # B 512, paper guidance, recorded, with the SPARSE forward kernel (DIFFKFC_CUDA_FWD_SPARSE=1):
    # the automatic choice, and the encoder's later blocks on triton from block 3
    step sample_fwd_sparse_auto 90 env DIFFKFC_CUDA_FWD_SPARSE=1 "$PY" $S --batch 512 --configs paper,paper+text \
      --paths graph --json "$WORK/sample_fwd_sparse_auto.json"
    step sample_fwd_sparse_triton_from_3 90 env DIFFKFC_CUDA_FWD_SPARSE=1 "$PY" $S --batch 512 \
      --configs paper,paper+text --paths graph --triton-from-block 3 --json "$WORK/sample_fwd_sparse_triton_from_3.json"
    ;;
  sample1)  # batch 1: recorded and compiled loops, and the kernels of one 2-row denoiser call
    step sample1 200 "$PY" $S --batch 1 --configs paper,paper+world,paper+text --paths graph,compiled --profile \
      --profile-batch 1 --budget-s 150 --json "$WORK/sample1.json"
    # the fused add + LayerNorm forced at batch 1 (default: from 8,192 rows): in a recorded loop
    # its Python launch cost is gone; the first H200 call had paper+text 70.4 -> 56.9 ms, paper 51.9 -> 51.1
    step sample1_fused 90 env DIFFKFC_FUSED_NORM=1 "$PY" $S --batch 1 --configs paper,paper+text --paths graph \
      --budget-s 60 --json "$WORK/sample1_fused.json"
    ;;
  sample1_autotune)  # batch 1, compiled with Inductor's GEMM autotuning (DIFFKFC_COMPILE_MODE)
    step sample1_autotune 240 env DIFFKFC_COMPILE_MODE=max-autotune-no-cudagraphs "$PY" $S --batch 1 --configs paper \
      --paths compiled --budget-s 200 --json "$WORK/sample1_autotune.json"
    ;;
  sdpa)  # the decoder's attention kernels (DIFFKFC_SDPA): PyTorch's choice, Flash, efficient; recorded loops
    for K in default flash efficient; do
      step sdpa_$K 90 env DIFFKFC_SDPA=${K#default} "$PY" $S --batch 1,512 --configs paper --paths graph \
        --json "$WORK/sdpa_$K.json"
    done
    ;;
  train)  # eager: fast and reference
    step train 80 "$PY" $T --paths fast,reference --json "$WORK/train.json"
    ;;
  train_wide)  # eager, the global DMA block on triton and on cuda (the default since 2026-12-17: dense SDPA)
    step train_wide_triton 40 env DIFFKFC_WIDE_BACKEND=triton "$PY" $T --paths fast --json "$WORK/train_wide_triton.json"
    step train_wide_cuda 40 env DIFFKFC_CUDA_MAX_DENSITY=1 "$PY" $T --paths fast --json "$WORK/train_wide_cuda.json"
    ;;
  compiled)  # the whole loss compiled (length buckets of 32), and the reference path in the same run
    step train_compiled 190 "$PY" $T --paths fast,reference --compile --length-bucket 32 --profile 3 \
      --json "$WORK/train_compiled.json"
    ;;
  compiled_wide)  # the whole loss compiled, the global DMA block on triton, then on cuda
    step train_compiled_wide_triton 130 env DIFFKFC_WIDE_BACKEND=triton "$PY" $T \
      --paths fast --compile --length-bucket 32 --json "$WORK/train_compiled_wide_triton.json"
    step train_compiled_wide_cuda 130 env DIFFKFC_CUDA_MAX_DENSITY=1 "$PY" $T \
      --paths fast --compile --length-bucket 32 --json "$WORK/train_compiled_wide_cuda.json"
    ;;
  compiled_triton)  # the whole loss compiled, every DMA block on the Triton kernels (traced by Inductor)
    step train_compiled_triton 150 env DIFFKFC_BACKEND=triton "$PY" $T --paths fast --compile --length-bucket 32 \
      --json "$WORK/train_compiled_triton.json"
    ;;
  minimal)  # the least a short call must bring: the whole loss compiled (one padded length), eager
    # fast and reference training, the cuda kernels' op tests
    step train_compiled 170 "$PY" $T --paths fast --compile --length-bucket 196 --profile 3 \
      --json "$WORK/train_compiled.json"
    step train 80 "$PY" $T --paths fast,reference --json "$WORK/train.json"
    step tests 90 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_dct.py tests/ops/test_dma.py \
      -k "cuda and not triton"
    ;;
  attention)  # the decoder's training attention, cuDNN against the triton op (self / cross); the Triton tiles with
    # DIFFKFC_TRITON_AHEAD 1 / 0; the Triton kernels' GPU tests (key bias ahead; key-masked attention with dropout)
    step attn_self 90 "$PY" benchmarks/bench_attention.py --tokens 64,96,128,160,192 --masks bool \
      --kernels default,triton --json "$WORK/attn_self.json"
    step attn_cross 90 "$PY" benchmarks/bench_attention.py --tokens 64,96,128,160,192 --masks bool \
      --kernels default,triton --key-delta -2 --json "$WORK/attn_cross.json"
    step tune 120 "$PY" benchmarks/tune_triton.py --json "$WORK/tune.json"
    step tests_attention 150 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_triton.py \
      tests/ops/test_triton_attention.py tests/ops/test_dma.py -k "triton or attention or ahead"
    ;;
  train_attention)  # the triton op's model and op tests (both dropout streams), then the decoder's attention at the op
    # level: cuDNN and the triton op with 4 float uniforms a Philox call, then the triton op with 8 16-bit numbers a call
    step tests_train_attention 150 "$PY" -m pytest -q -p no:cacheprovider tests/model/test_train_attention.py \
      tests/ops/test_triton_attention.py
    step attn_self 90 "$PY" benchmarks/bench_attention.py --tokens 64,96,128,160,192 --masks bool \
      --kernels default,triton --json "$WORK/attn_self.json"
    step attn_self_draws8 60 env DIFFKFC_TRITON_DROPOUT_DRAWS=8 "$PY" benchmarks/bench_attention.py \
      --tokens 64,96,128,160,192 --masks bool --kernels triton --json "$WORK/attn_self_draws8.json"
    ;;
  train_attn_sdpa|train_attn_triton)  # the compiled step-graph training step at a fixed 158 frames (160 tokens), the
    # decoder's attention on SDPA (cuDNN) or on the triton op: one a call (the compile took over 150 s on an H100,
    # 2026-12-23), the two calls back to back on one warm machine
    if [ "$P" = train_attn_sdpa ]; then A=sdpa; else A=triton; fi
    step "train_attn_$A" 420 env DIFFKFC_TRAIN_ATTENTION=$A "$PY" $T --paths fast --compile --step-graphs \
      --min-frames 158 --max-frames 158 --json "$WORK/train_attn_$A.json"
    ;;
  train_attention_grouped)  # the same on length-grouped 40-196-frame batches (the target's), triton op only
    step train_attn_grouped 560 env DIFFKFC_TRAIN_ATTENTION=triton "$PY" $T --paths fast --compile --step-graphs \
      --length-bucket 32 --group-by-length 50 --json "$WORK/train_attn_grouped.json"
    ;;
  train_grouped)  # the target's training step (length-grouped 40-196-frame batches, compiled, step graphs) and the
    # pure-PyTorch step in the same run, with the environment knobs of $TRAIN_KNOBS (e.g. "DIFFKFC_TRAIN_ATTENTION=triton
    # DIFFKFC_TRITON_DROPOUT_DRAWS=8") and more bench_train arguments in $TRAIN_ARGS (e.g. "--inductor-options
    # fallback_random=true"), then a 6-step profile with the GPU time by kernel class
    # shellcheck disable=SC2086
    step train_grouped 560 env ${TRAIN_KNOBS:-} "$PY" $T --paths fast,reference --compile --step-graphs \
      --length-bucket 32 --group-by-length 50 ${TRAIN_ARGS:-} --profile 6 --json "$WORK/train_grouped.json"
    ;;
  layer_attention)  # the Triton training attention's GPU tests (the >= 32-key tiles with dropout, the opaque pair),
    # then the compiled decoder layers as the training step compiles them (fallback_random and mix-order reductions
    # off) on cuDNN, the triton_op and the opaque custom_op, with profiles
    step tests_attention 150 "$PY" -m pytest -q -n 8 -p no:cacheprovider tests/ops/test_triton_attention.py \
      tests/model/test_train_attention.py
    step layer_attention 300 "$PY" benchmarks/bench_layer.py --variants sdpa:0:0,triton:0:0,triton_opaque:0:0 \
      --profile 14 --json "$WORK/layer_attention.json"
    ;;
  split_tests)  # the GPU tests of the split q / k / v projections, the bf16 residual (eager and compiled) and
    # the clipping in fused Adam (eager and step graphs)
    step tests_split 240 "$PY" -m pytest -q -p no:cacheprovider tests/model/test_split_projections.py \
      tests/model/test_bf16_residual.py tests/train/test_clipping.py
    ;;
  dropout_tests)  # the hash dropout's and the prefetch's GPU tests alone (before train_dropout in one call)
    # shellcheck disable=SC2086
    step tests_dropout 180 "$PY" -m pytest -q -p no:cacheprovider $DROPOUT_TESTS
    ;;
  dropout_quick)  # the hash dropout's and the prefetch's GPU tests, then the compiled decoder layers with Inductor's
    # Philox dropout and with the hash ($LAYER_VARIANTS), with profiles
    # shellcheck disable=SC2086
    step tests_dropout_quick 180 "$PY" -m pytest -q -p no:cacheprovider $DROPOUT_TESTS
    step layer_dropout 200 "$PY" benchmarks/bench_layer.py --profile 14 --json "$WORK/layer_dropout.json" \
      --variants ${LAYER_VARIANTS:-sdpa:0:0:native,sdpa:0:0:hash}
    ;;
  train_dropout)  # the target's training step, fast path only, for each of $TRAIN_VARIANTS (default "native hash"):
    # native / hash: Inductor's Philox dropout or the hash (diffkfc.model.dropout); *_static: one static graph per
    # padded length (bench_train --shapes static); hash_opaque: the hash with the opaque Triton attention;
    # hash_combo / native_combo: with Inductor's combo kernels (independent small kernels launched as one); split /
    # packed: the decoder's q, k, v as three GEMMs or the packed one (DIFFKFC_SPLIT_QKV)
    # bf16res: the decoder's residual stream in bf16 (DIFFKFC_BF16_RESIDUAL=1); clipadam: the
    # clipping folded into fused Adam's grad_scale (DIFFKFC_CLIP_IN_ADAM=1); bf16res_clip: both; native_pdl: Inductor's
    # Triton kernels with programmatic dependent launch (Hopper: a kernel's prologue under the last one's tail);
    # any variant with the suffix _prof (e.g. split_prof, native_prof): the same, then a 6-step profile;
    # native_autotune: Inductor times Triton GEMM tiles (split-K by decomposition from K / max(M, N) >= 16)
    # against cuBLAS for every product; on an H200 (2026-12-24) timing 29 products took 463 s and the call's
    # 600 s ended inside the first graph, so it does not fit a call (cuBLAS won the weight gradients anyway)
    # native_multi: Inductor's multi-kernels (persistent and looped variants of each reduction, the faster picked
    # at run time per size: the dynamic-length graph's reductions without a static size);
    # *_static with TRAIN_PARALLEL=1: $WARM_PARTS runs first compile a share of the lengths each (--warm-cache)
    # TRAIN_PARALLEL=1: the variants side by side (bench_train --take-turns: they compile together, then time
    # one at a time, nothing else on the GPU), so that a call's 600 s hold more than two compiles
    names=(); knob_list=(); arg_list=()
    for v in ${TRAIN_VARIANTS:-native hash}; do
      prof=""  # any variant with the suffix _prof: the same, then a 6-step profile
      case "$v" in *_prof) prof="--profile 6" ;; esac
      case "${v%_prof}" in
        native) knobs="DIFFKFC_TRAIN_DROPOUT=native"; args="" ;;
        hash) knobs="DIFFKFC_TRAIN_DROPOUT=hash"; args="" ;;
        native_static) knobs="DIFFKFC_TRAIN_DROPOUT=native"; args="--shapes static" ;;
        hash_static) knobs="DIFFKFC_TRAIN_DROPOUT=hash"; args="--shapes static" ;;
        hash_opaque) knobs="DIFFKFC_TRAIN_DROPOUT=hash DIFFKFC_TRAIN_ATTENTION=triton DIFFKFC_TRITON_ATTENTION_OPAQUE=1"
          args="" ;;
        hash_combo) knobs="DIFFKFC_TRAIN_DROPOUT=hash"; args="--inductor-options combo_kernels=true" ;;
        native_combo) knobs="DIFFKFC_TRAIN_DROPOUT=native"; args="--inductor-options combo_kernels=true" ;;
        split) knobs="DIFFKFC_TRAIN_DROPOUT=native DIFFKFC_SPLIT_QKV=1"; args="" ;;
        packed) knobs="DIFFKFC_TRAIN_DROPOUT=native DIFFKFC_SPLIT_QKV=0"; args="" ;;
        bf16res) knobs="DIFFKFC_TRAIN_DROPOUT=native DIFFKFC_BF16_RESIDUAL=1"; args="" ;;
        bf16res_clip) knobs="DIFFKFC_TRAIN_DROPOUT=native DIFFKFC_BF16_RESIDUAL=1 DIFFKFC_CLIP_IN_ADAM=1"; args="" ;;
        clipadam) knobs="DIFFKFC_TRAIN_DROPOUT=native DIFFKFC_CLIP_IN_ADAM=1"; args="" ;;
        native_pdl) knobs="DIFFKFC_TRAIN_DROPOUT=native TORCHINDUCTOR_ENABLE_PDL=1"; args="" ;;
        native_multi) knobs="DIFFKFC_TRAIN_DROPOUT=native TORCHINDUCTOR_MULTI_KERNEL=1"; args="" ;;
        native_autotune) knobs="DIFFKFC_TRAIN_DROPOUT=native TORCHINDUCTOR_MAX_AUTOTUNE_GEMM=1"
          knobs="$knobs TORCHINDUCTOR_DECOMPOSE_K_THRESHOLD=16"; args="" ;;
        *) echo "train_dropout: unknown variant $v" | tee -a "$LOG"; FAILED=1; continue ;;
      esac
      name="train_$v"; k=2  # a variant listed twice (e.g. "native bf16res native": the order's effect) keeps both
      while [ -e "$WORK/$name.json" ] || [[ " ${names[*]} " == *" $name "* ]]; do name="train_${v}_$k"; k=$((k + 1)); done
      names+=("$name"); knob_list+=("$knobs"); arg_list+=("$args $prof")
    done
    turns=""; limit=${TRAIN_LIMIT:-400}
    if [ "${TRAIN_PARALLEL:-0}" = 1 ]; then
      rm -rf "$WORK/turns"; turns="--take-turns $WORK/turns --parties ${#names[@]}"; limit=${TRAIN_LIMIT:-520}
    fi
    for i in "${!names[@]}"; do
      name=${names[$i]}
      # shellcheck disable=SC2086
      run_variant() {
        # a static variant run side by side first fills the compile cache: $WARM_PARTS runs at once (default 6),
        # each compiling its share of the padded lengths (bench_train --warm-cache I/K); the timed run reads
        # them back (a static run alone compiles six graphs one after the other, ~100 s each)
        local cmd=(env ${knob_list[$i]} "$PY" $T --paths fast --compile --step-graphs --length-bucket 32
          --group-by-length 50 ${arg_list[$i]} ${TRAIN_ARGS:-})
        if [ -n "$turns" ] && [[ " ${arg_list[$i]} " == *" --shapes static "* ]]; then
          local parts=${WARM_PARTS:-6} w
          for ((w = 0; w < parts; w++)); do
            step "${name}_warm$w" "${WARM_LIMIT:-330}" "${cmd[@]}" --warm-cache "$w/$parts" \
              --json "$WORK/${name}_warm$w.json" &
          done
          wait
        fi
        step "$name" "$limit" "${cmd[@]}" $turns --json "$WORK/$name.json"
      }
      if [ -n "$turns" ]; then
        (run_variant; echo "$FAILED" >"$WORK/$name.failed") &
      else
        run_variant
      fi
    done
    if [ -n "$turns" ]; then
      wait
      for name in "${names[@]}"; do [ "$(cat "$WORK/$name.failed" 2>/dev/null)" = 0 ] || FAILED=1; done
    fi
    ;;
  tune)  # candidate Triton tiles at issue 16's kernel shapes (benchmarks/tune_triton.py)
    step tune 200 "$PY" benchmarks/tune_triton.py --json "$WORK/tune.json"
    ;;
  graphs)  # the whole loss compiled with CUDA graphs (reduce-overhead), and the pure-PyTorch step in the same run
    step train_graphs 170 "$PY" $T --paths fast,reference --compile --compile-mode reduce-overhead --length-bucket 32 \
      --json "$WORK/train_graphs.json"
    ;;
  graphs_grouped)  # the CUDA-graph training step on length-grouped batches (diffkfc train --group-by-length 50:
    # the timed batches evenly spaced over a run of 50 length-sorted ones), and the pure-PyTorch step on the same batches.
    # A call of its own: the timed batches span 6 padded lengths (64 .. 196), each compiled and recorded once; at 230 s
    # an H200 was still warming up (2026-12-17, fourteenth session)
    step train_graphs_grouped 540 "$PY" $T --paths fast,reference --compile --compile-mode reduce-overhead \
      --length-bucket 32 --group-by-length 50 --json "$WORK/train_graphs_grouped.json"
    ;;
  graphs_step)  # the whole step (loss, backward, clipping, Adam) as one CUDA graph per batch shape (--step-graphs),
    # the loss compiled in the default mode: its GPU tests; random batches with the pure-PyTorch step in the same run;
    # length-grouped batches; the eager network recorded the same way
    step step_graphs_tests 150 "$PY" -m pytest -q -p no:cacheprovider tests/train/test_step_graphs.py \
      tests/train/test_step_sync.py
    step train_step_graphs 240 "$PY" $T --paths fast,reference --compile --step-graphs --length-bucket 32 \
      --json "$WORK/train_step_graphs.json"
    step train_step_graphs_grouped 240 "$PY" $T --paths fast --compile --step-graphs --length-bucket 32 \
      --group-by-length 50 --json "$WORK/train_step_graphs_grouped.json"
    step train_step_graphs_eager 90 "$PY" $T --paths fast --step-graphs --length-bucket 32 --group-by-length 50 \
      --json "$WORK/train_step_graphs_eager.json"
    ;;
  graphs_step_grouped)  # only the length-grouped run of graphs_step (compiled, then the eager network), with the
    # step-graph tests first
    step step_graphs_tests 150 "$PY" -m pytest -q -p no:cacheprovider tests/train/test_step_graphs.py \
      tests/train/test_step_sync.py
    step train_step_graphs_grouped 300 "$PY" $T --paths fast --compile --step-graphs --length-bucket 32 \
      --group-by-length 50 --json "$WORK/train_step_graphs_grouped.json"
    ;;
  train_fwd_sparse)  # the length-grouped step-graph training step (as graphs_step_grouped, no tests) with the
    # tile forward kernel (DIFFKFC_CUDA_FWD_SPARSE=0), then with the SPARSE one (1)
    for V in 0 1; do
      step "train_grouped_fwd_sparse$V" 285 env DIFFKFC_CUDA_FWD_SPARSE=$V "$PY" $T --paths fast --compile \
        --step-graphs --length-bucket 32 --group-by-length 50 --json "$WORK/train_grouped_fwd_sparse$V.json"
    done
    ;;
  train_knobs|train_knobs_combo)  # the length-grouped step-graph training step (as graphs_step_grouped, no tests):
    # the default, then with Inductor's coordinate-descent tuning of its generated kernels (train_knobs) or its combo
    # kernels (train_knobs_combo). A fresh machine's first compile took over 200 s (2026-12-23), so one variant a call;
    # the float-bias masks (DIFFKFC_SDPA_MASK=bias) were measured then: 15.8 against 15.7 ms
    if [ "$P" = train_knobs ]; then KNOB=coordinate_descent_tuning=true; else KNOB=combo_kernels=true; fi
    step train_knobs_default 270 "$PY" $T --paths fast --compile --step-graphs --length-bucket 32 --group-by-length 50 \
      --json "$WORK/train_knobs_default.json"
    step "train_knobs_${KNOB%%=*}" 300 "$PY" $T --paths fast --compile --step-graphs --length-bucket 32 \
      --group-by-length 50 --inductor-options "$KNOB" --json "$WORK/train_knobs_${KNOB%%=*}.json"
    ;;
  graphs_cdt)  # the same with Inductor's coordinate-descent tuning of its generated kernels (reductions:
    # the LayerNorm / dropout backward), fast path only
    step train_graphs_cdt 260 "$PY" $T --paths fast --compile --compile-mode reduce-overhead --length-bucket 32 \
      --inductor-options coordinate_descent_tuning=true --json "$WORK/train_graphs_cdt.json"
    ;;
  graphs_triton)  # the CUDA-graph training step with every DMA block on the Triton kernels, fast path only
    step train_graphs_triton 200 env DIFFKFC_BACKEND=triton "$PY" $T --paths fast --compile \
      --compile-mode reduce-overhead --length-bucket 32 --json "$WORK/train_graphs_triton.json"
    ;;
  train_ab)  # does the step train as well with $AB_KNOB (default DIFFKFC_BF16_RESIDUAL) on? `diffkfc train` on the
    # carried data (carry .carry/deepmimic), paper preset, compiled with step graphs, $AB_STEPS steps (default 4000)
    # from seed 0 with it off, then on; the two log.jsonl side by side
    knob=${AB_KNOB:-DIFFKFC_BF16_RESIDUAL}
    for v in 0 1; do
      rm -rf "/tmp/train_ab_$v"
      step "train_ab_$v" 280 env "$knob=$v" "$PY" -m diffkfc train --data .carry/deepmimic --out "/tmp/train_ab_$v" \
        --preset paper --compile --step-graphs --length-bucket 32 --group-by-length 50 --batch-size 64 \
        --max-steps "${AB_STEPS:-4000}" --save-every 1000000 --log-every 250 --seed 0
      cp "/tmp/train_ab_$v/log.jsonl" "$WORK/train_ab_${v}_log.jsonl" 2>/dev/null || true
    done
    "$PY" - "$WORK" "$knob" <<'PYEOF' 2>&1 | tee -a "$LOG"
import json, pathlib, sys
work, knob = pathlib.Path(sys.argv[1]), sys.argv[2]
runs = [[json.loads(line) for line in (work / f"train_ab_{v}_log.jsonl").read_text().splitlines()]
        if (work / f"train_ab_{v}_log.jsonl").exists() else [] for v in (0, 1)]
print(f"step  loss {knob}=0  loss {knob}=1  simple =0  simple =1  steps/s =0  =1")
for a, b in zip(*runs):
    print(f"{a['step']:5d}  {a['loss']:10.4f}  {b['loss']:10.4f}  {a['simple']:9.4f}  {b['simple']:9.4f}  "
          f"{a['steps_per_s']:6.1f}  {b['steps_per_s']:6.1f}")
PYEOF
    ;;
  train_cli)  # the loop users run: `diffkfc train` on the carried data (.carry/deepmimic), paper preset,
    # compiled with CUDA graphs (logging, EMA and checkpoints around the graph-replayed step), then resumed
    rm -rf /tmp/train_cli
    step train_cli 200 "$PY" -m diffkfc train --data .carry/deepmimic --out /tmp/train_cli --preset paper \
      --compile --compile-mode reduce-overhead --length-bucket 32 --batch-size 64 --max-steps 300 \
      --save-every 150 --log-every 50
    step train_cli_resume 120 "$PY" -m diffkfc train --resume /tmp/train_cli --compile --compile-mode reduce-overhead \
      --length-bucket 32 --batch-size 64 --max-steps 400 --save-every 100 --log-every 50
    cp /tmp/train_cli/log.jsonl "$WORK/train_cli_log.jsonl" 2>/dev/null || true
    ;;
  train_cli_graphs)  # the same loop with the whole step as one CUDA graph per batch shape (--step-graphs), on
    # length-grouped batches, then resumed: steps/s in log.jsonl, and the resume exact
    rm -rf /tmp/train_cli_graphs
    step train_cli_graphs 240 "$PY" -m diffkfc train --data .carry/deepmimic --out /tmp/train_cli_graphs --preset paper \
      --compile --step-graphs --length-bucket 32 --group-by-length 50 --batch-size 64 --max-steps 300 \
      --save-every 150 --log-every 50
    step train_cli_graphs_resume 150 "$PY" -m diffkfc train --resume /tmp/train_cli_graphs --compile --step-graphs \
      --length-bucket 32 --max-steps 400 --save-every 100 --log-every 50
    cp /tmp/train_cli_graphs/log.jsonl "$WORK/train_cli_graphs_log.jsonl" 2>/dev/null || true
    ;;
  train_cli_static)  # the train_cli_graphs loop with a static graph per padded length (--compile-shapes static),
    # compiled ahead by $COMPILE_WORKERS (default 6) processes side by side (--compile-workers): the compile time in
    # the log ("compiled N padded lengths ... in S s"), steps/s in log.jsonl
    rm -rf /tmp/train_cli_static
    step train_cli_static "${TRAIN_LIMIT:-420}" "$PY" -m diffkfc train --data .carry/deepmimic --out /tmp/train_cli_static \
      --preset paper --compile --compile-shapes static --compile-workers "${COMPILE_WORKERS:-6}" --step-graphs \
      --length-bucket 32 --group-by-length 50 --batch-size 64 --max-steps 300 --save-every 300 --log-every 50
    cp /tmp/train_cli_static/log.jsonl "$WORK/train_cli_static_log.jsonl" 2>/dev/null || true
    ;;
  train_cli_workers)  # the train_cli_graphs loop with the batches collated in the main process (--num-workers 0, the
    # default) and in 2 data-loader workers: whether the ~3-6 ms of host collation per batch costs step time
    for W in 0 2; do
      rm -rf "/tmp/train_cli_workers$W"
      step "train_cli_workers$W" 240 "$PY" -m diffkfc train --data .carry/deepmimic --out "/tmp/train_cli_workers$W" \
        --preset paper --compile --step-graphs --length-bucket 32 --group-by-length 50 --batch-size 64 \
        --max-steps 300 --save-every 300 --log-every 50 --num-workers $W
      cp "/tmp/train_cli_workers$W/log.jsonl" "$WORK/train_cli_workers${W}_log.jsonl" 2>/dev/null || true
    done
    ;;
  combo)  # the whole loss compiled with Inductor's combo kernels (independent small kernels launched as one)
    step train_combo 170 "$PY" $T --paths fast --compile --inductor-options combo_kernels=true --length-bucket 32 \
      --json "$WORK/train_combo.json"
    ;;
  *)
    echo "usage: $0 PART... (attention train_attention train_attn_sdpa train_attn_triton train_attention_grouped changed ops dct_tests dct_few ncu_dct profile_dma profile_dkdv_skip variants world world_b8 sample1_short kernels check report jobs sampling_tests verify sample sample_triton_blocks sample_fwd_sparse sample1 sample1_autotune sdpa train train_wide compiled compiled_wide compiled_triton graphs graphs_grouped graphs_step graphs_step_grouped train_fwd_sparse train_knobs train_knobs_combo graphs_cdt train_cli_graphs train_cli_workers dkdv_skip bwd_sparse fwd_sparse graphs_triton train_cli combo tune minimal split_tests dropout_tests train_dropout train_ab)" >&2
    exit 2
    ;;
esac
done

tar -czf "$FINAL/targets_$PART.tar.gz" -C "$WORK" . 2>/dev/null || true
rm -f "$LIVE"
if [ "${INDUCTOR_CACHE_OUT:-0}" = 1 ] && [ -d "$CACHE_DIR" ]; then
  tar -czf "$WORK/inductor_cache.tar.gz" -C "$CACHE_DIR" . 2>/dev/null
  size=$(stat -c %s "$WORK/inductor_cache.tar.gz" 2>/dev/null || echo 0)
  if [ "$size" -gt 0 ] && [ "$size" -le $((16 * 1024 * 1024 - 4096)) ]; then
    mv "$WORK/inductor_cache.tar.gz" "$FINAL/inductor_cache.tar.gz"
    echo "inductor cache: $((size / 1024)) KiB packed into \$OUT/inductor_cache.tar.gz" | tee -a "$LOG"
  else
    echo "inductor cache: $((size / 1024)) KiB packed, over the 16 MiB that comes back; not returned" | tee -a "$LOG"
  fi
fi
echo "=== summary" | tee -a "$LOG"
"$PY" - "$WORK" <<'EOF' 2>&1 | tee -a "$LOG"
import json, pathlib, sys
work = pathlib.Path(sys.argv[1])
for f in sorted(work.glob("*.json")):
    d = json.loads(f.read_text())
    if "results" in d:  # bench_train
        for r in d["results"]:
            if "warm_cache" in r:  # --warm-cache: compiles only
                print(f"{f.stem}: warm cache {r['warm_cache']} lengths {r['padded_lengths']} {r['compile_s']:.0f} s "
                      f"{r.get('compile_counters')}")
                continue
            print(f"{f.stem}: {r['path']:>9} {r['precision']} compiled={r['compiled']} {r.get('compile_mode') or ''} "
                  f"{r['ms_per_step']:.1f} ms/step (median {r.get('step_ms_median', float('nan')):.2f}, "
                  f"max {r.get('step_ms_max', float('nan')):.2f}) {r['samples_per_s']:.0f} samples/s "
                  f"{100 * r.get('fraction_of_matmul', 0):.1f} % of matmul"
                  + (f" step graphs {r['step_graphs']}" if r.get("step_graphs") else "")
                  + (f" gc {r['gc_pauses']}" if r.get("gc_pauses") else "")
                  + (f" knobs {r['knobs']}" if r.get("knobs") else "")
                  + (f" compile {r['compile_counters']}" if r.get("compile_counters") else ""))
        if d.get("ratio_reference_over_fast"):
            print(f"{f.stem}: reference/fast = {d['ratio_reference_over_fast']:.2f}x")
    elif "matmul" in d:  # bench_sample
        print(f"{f.stem}: {d['device']}, matmul {d['matmul']['tflops']:.0f} TFLOP/s")
        for r in d["rows"]:
            print(f"  B={r['batch']:<4} {r['config']:>10} {r['path']:>9} {r['precision']:>9} {r['ms_per_motion']:9.2f} "
                  f"ms/motion  loop {100 * r['loop_fraction_of_matmul']:5.1f} %")
        for r in d.get("ratios", []):
            print(f"  reference/{r.get('path', 'fast')} B={r['batch']} {r['config']}: {r['ratio']:.2f}x")
        for r in d.get("denoiser", []):
            print(f"  denoiser {r['config']} rows={r['rows']} {r['precision']}: {r['ms']:.2f} ms, "
                  f"{100 * r['fraction_of_matmul']:.1f} % of matmul")
    elif "best" in d:  # tune_triton
        for r in d["best"]:
            print(f"tune {r['case']:<38} {r['kernel']:<5} best {tuple(r['tile'])} {r['gpu_ms']:.4f} ms "
                  f"(default {r['default_ms']})")
    elif d.get("rows") and "writers" in d["rows"][0]:  # bench_write
        for r in d["rows"]:
            print(f"write {','.join(r['formats'])} writers={r['writers']}: {r['motions_per_s']:.1f} motions/s")
    elif d.get("rows") and "ms_per_layer" in d["rows"][0]:  # bench_layer
        for r in d["rows"]:
            print(f"layer {r['attention']} fallback_random={int(r['fallback_random'])} "
                  f"mix_order={int(r['mix_order_reduction'])} dropout={r.get('dropout', 'native')}: "
                  f"{r['ms']:.3f} ms ({r['ms_per_layer']:.3f} a layer)")
    elif "rows" in d:  # bench_ops
        for r in d["rows"]:
            x = r.get("extra") or {}
            print(f"{r['op'][:4]} {r['case']:<28} {r['dtype']:<9} {r['impl']:<22} fwd {r['fwd_ms']} "
                  f"fwd+bwd {r['fwdbwd_ms']} GPU fwd {x.get('fwd_gpu_ms')} GPU f+b {x.get('fwdbwd_gpu_ms')} {r['note']}")
EOF
exit $FAILED
