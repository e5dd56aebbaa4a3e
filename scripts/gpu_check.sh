#!/usr/bin/env bash
# GPU check of diffkfc on the lent device machine (SPEC §2.4): build the extension with
# the CUDA kernels in place, run the operator tests (every backend, `cuda` included) and
# the operator benchmark. Run from the repository root:
#
#     bash scripts/gpu_check.sh [extra pytest args, e.g. more test paths]
#     bash scripts/gpu_check.sh -n 6 tests/model/test_gpu.py   # pytest-xdist: 6 workers
#
# With `-n 6` (pytest-xdist is in the device image) tests/ops + tests/model/test_gpu.py
# took 115 s on an H200 (2026-12-15); serially they do not fit 240 s.
#
# Needs: CUDA torch, nvcc, pytest, hypothesis (triton optional). No network.
# Results go to $OUT (default ./gpu_out), at most 8 files:
#   summary.txt  versions, devices and the status of every step
#   build.log    python setup.py build_ext --inplace
#   ptxas.log    nvcc --resource-usage of csrc/cuda/*.cu for sm_90a
#   tests.log    python -m pytest -q tests/ops -k "$GPU_CHECK_K" ARGS (default: not cpu)
#   bench.log, bench_ops.json   benchmarks/bench_ops.py (if present)
#   profile.log  benchmarks/profile_ops.py: per-kernel times (GPU_CHECK_PROFILE=0 skips)
#   wheel.log    scripts/gpu_wheel_check.sh: the CUDA wheel built, installed into a clean
#                venv, tests/ops and a guided sample run from it (its status lines and
#                build_info() go to summary.txt; GPU_CHECK_WHEEL=0 skips; about 3-4 min,
#                so with the benchmark it may not fit one 600 s call: run
#                `bash scripts/gpu_wheel_check.sh -n 6` as a call of its own then)
# Every step runs even if an earlier one failed; the exit status is non-zero if any failed.
set -u -o pipefail

cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${OUT:-$ROOT/gpu_out}
mkdir -p "$OUT"
PY=${PYTHON:-python}

export NCCL_NVLS_ENABLE=0
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a}
export MAX_JOBS=${MAX_JOBS:-16}
export DIFFKFC_FORCE_CUDA=1
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH}
export PYTHONDONTWRITEBYTECODE=1

SUMMARY=$OUT/summary.txt
: >"$SUMMARY"
FAILED=0
note() { echo "$*" | tee -a "$SUMMARY"; }

# step NAME TIMEOUT_S LOG CMD...: run CMD with a time limit, log it, record the status.
step() {
  local name=$1 limit=$2 log=$3
  shift 3
  local t0=$SECONDS
  note "== $name: $*"
  timeout --signal=INT --kill-after=20 "$limit" "$@" >"$log" 2>&1
  local rc=$?
  local dt=$((SECONDS - t0))
  if [ $rc -eq 0 ]; then
    note "== $name: ok (${dt}s)"
  else
    FAILED=1
    [ $rc -eq 124 ] && note "== $name: TIMED OUT after ${limit}s" || note "== $name: FAILED rc=$rc (${dt}s)"
    tail -n 40 "$log" | sed 's/^/   | /'
  fi
  return 0
}

{
  echo "date: $(date -u +%FT%TZ)  host: $(hostname)  git: $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
  nvidia-smi -L 2>&1 || echo "nvidia-smi failed"
  nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader 2>&1 || true
  command -v nvcc >/dev/null && nvcc --version | tail -n 2 || echo "nvcc: not found"
  "$PY" - <<'EOF' 2>&1
import sys, torch
print(f"python {sys.version.split()[0]}  torch {torch.__version__}  cuda {torch.version.cuda}  "
      f"cuda available {torch.cuda.is_available()}  devices {torch.cuda.device_count()}")
for i in range(torch.cuda.device_count()):
    p = torch.cuda.get_device_properties(i)
    print(f"  cuda:{i} {p.name} cc {p.major}.{p.minor} sms {p.multi_processor_count} mem {p.total_memory / 2**30:.1f} GiB")
try:
    import triton
    print(f"triton {triton.__version__}")
except Exception as exc:
    print(f"triton: not importable ({exc})")
EOF
} | tee -a "$SUMMARY"

# 1. Build the extension in place (no pip: it could try to fetch build dependencies).
rm -f diffkfc/_C*.so
step build 200 "$OUT/build.log" "$PY" setup.py build_ext --inplace
"$PY" - <<'EOF' 2>&1 | tee -a "$SUMMARY" || { FAILED=1; note "== extension: the CUDA kernels did not load"; }
import os, torch, diffkfc, diffkfc.ops as o
s = o.extension_status()
print("extension status:", s)
print("backends (cuda):", o.available_backends("cuda"))
if s["extension"]:
    import diffkfc._C as c
    print("diffkfc from", diffkfc.__file__, "; _C from", c.__file__)
    assert os.path.dirname(os.path.abspath(c.__file__)) == os.path.join(os.getcwd(), "diffkfc"), "stale _C"
assert s["cuda_kernels"], "the CUDA kernels are not in the extension"
EOF

# 2. Register / spill report of the kernels for the H100 target (cheap, no GPU needed).
if command -v nvcc >/dev/null && [ "${GPU_CHECK_PTXAS:-1}" = 1 ]; then
  step ptxas 40 "$OUT/ptxas.log" bash -c '
    for f in csrc/cuda/*.cu; do
      echo "### $f"
      nvcc -c -std=c++17 -O3 --use_fast_math --expt-relaxed-constexpr \
        -gencode=arch=compute_90a,code=sm_90a --resource-usage "$f" -o /dev/null 2>&1 &
    done; wait'
  note "   ptxas: $(grep -cE 'bytes spill' "$OUT/ptxas.log") kernels, $(grep -E 'bytes spill' "$OUT/ptxas.log" \
    | grep -vc ' 0 bytes spill stores, 0 bytes spill loads') with spills"
fi

# 3. Operator tests (all backends usable here: cpp on CPU, cuda and triton on the GPU).
# GPU_CHECK_K (default "not cpu") selects them: the CPU-device cases ran in CI already (a
# -k among the script's arguments replaces it; GPU_CHECK_K="" runs everything).
KSEL=()
[ -n "${GPU_CHECK_K-not cpu}" ] && KSEL=(-k "${GPU_CHECK_K-not cpu}")
step tests "${GPU_CHECK_TEST_S:-240}" "$OUT/tests.log" "$PY" -m pytest -q -p no:cacheprovider tests/ops "${KSEL[@]}" "$@"
note "   tests: $(grep -E '(passed|failed|error)' "$OUT/tests.log" | tail -n 1)"

# 4. Operator benchmark.
if [ -f benchmarks/bench_ops.py ]; then
  step bench "${GPU_CHECK_BENCH_S:-200}" "$OUT/bench.log" "$PY" benchmarks/bench_ops.py --json "$OUT/bench_ops.json" ${GPU_CHECK_BENCH_ARGS:-}
  tail -n 30 "$OUT/bench.log"
else
  note "== bench: benchmarks/bench_ops.py not present, skipped"
fi

# 5. Per-kernel profile of the automatic backend at the model's shape (where the time goes).
if [ -f benchmarks/profile_ops.py ] && [ "${GPU_CHECK_PROFILE:-1}" = 1 ]; then
  step profile 60 "$OUT/profile.log" bash -c "$PY benchmarks/profile_ops.py && $PY benchmarks/profile_ops.py --dtype bfloat16 --density 1.0"
fi

# 6. The CUDA wheel in a clean environment (its own timeouts per step).
if [ "${GPU_CHECK_WHEEL:-1}" = 1 ]; then
  note "== wheel: bash scripts/gpu_wheel_check.sh ${GPU_CHECK_WHEEL_ARGS:--n 6}"
  # The wheel gets build_wheel.sh's default architectures, not this script's 9.0a
  # (GPU_CHECK_WHEEL_ARCHS sets them), and imports nothing from the checkout.
  WHEEL_SUMMARY=$SUMMARY TORCH_CUDA_ARCH_LIST="${GPU_CHECK_WHEEL_ARCHS:-}" env -u PYTHONPATH \
    bash scripts/gpu_wheel_check.sh ${GPU_CHECK_WHEEL_ARGS:--n 6} >/dev/null 2>&1 || FAILED=1
fi

note "== total ${SECONDS}s; $([ $FAILED -eq 0 ] && echo 'ALL OK' || echo 'SOME STEPS FAILED')"
exit $FAILED
