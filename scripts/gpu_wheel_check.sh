#!/usr/bin/env bash
# The CUDA wheel on the GPU machine (issue 13): build it, install it into a clean virtual
# environment, run tests/ops and a guided sampling call from the installed wheel, log the
# wheel name and build_info(). Run from the repository root (scripts/gpu_check.sh calls it
# as its last step unless GPU_CHECK_WHEEL=0):
#
#     bash scripts/gpu_wheel_check.sh [extra pytest args, e.g. -n 6]
#
# No network is needed: the venv is made with --system-site-packages (torch, triton, pytest,
# hypothesis come from the image) and the wheel installed with --no-deps --no-index.
# TORCH_CUDA_ARCH_LIST defaults as in scripts/build_wheel.sh (torch's among 8.0 8.6 8.9 9.0,
# +PTX on the newest). The tests run from a temporary directory holding copies of
# tests/conftest.py and tests/ops (test_cuda_build.py, which compiles the checkout's
# csrc/, is left out), so `import diffkfc` resolves to the wheel.
#
# Results in $OUT (default ./gpu_out), two files: wheel.txt (the status of every step, the
# wheel name, build_info(), versions; WHEEL_SUMMARY=FILE appends them there instead, as
# gpu_check.sh does with its summary.txt) and wheel.log (the build, smoke report, test and
# sampling output). The tests take GPU_CHECK_K like gpu_check.sh (default "not cpu": the
# CPU cases run in make test); extra arguments go to pytest (e.g. -n 6 with pytest-xdist).
# Time limits: WHEEL_BUILD_S (default 420), WHEEL_TEST_S (300), WHEEL_SAMPLE_S (180).
set -u -o pipefail

cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${OUT:-$ROOT/gpu_out}
mkdir -p "$OUT"
PY=${PYTHON:-python}
WORK=$(mktemp -d "${TMPDIR:-/tmp}/diffkfc-gpu-wheel.XXXXXX")
DEVICE=${WHEEL_DEVICE:-cuda}  # cpu: a dry run of this script without a GPU (a CPU wheel)
export MAX_JOBS=${MAX_JOBS:-16}
export NCCL_NVLS_ENABLE=0
unset PYTHONPATH DIFFKFC_NO_EXT DIFFKFC_FORCE_CPU DIFFKFC_BACKEND TRITON_INTERPRET

if [ -n "${WHEEL_SUMMARY:-}" ]; then LOG=$WHEEL_SUMMARY; else LOG=$OUT/wheel.txt; : >"$LOG"; fi
DETAIL=$OUT/wheel.log
: >"$DETAIL"
FAILED=0
note() { echo "$*" | tee -a "$LOG"; }
section() { echo "######## $*" >>"$DETAIL"; }
t0=$SECONDS

# 1. Build the CUDA wheel.
note "== wheel build: bash scripts/build_wheel.sh --out $WORK/dist (TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-default})"
section "build: bash scripts/build_wheel.sh --out $WORK/dist"
if timeout --signal=INT "${WHEEL_BUILD_S:-420}" bash scripts/build_wheel.sh --out "$WORK/dist" >"$WORK/build.log" 2>&1; then
  cat "$WORK/build.log" >>"$DETAIL"
  WHEEL=$(tail -n 1 "$WORK/build.log")
  note "== wheel build: ok ($((SECONDS - t0))s): $(basename "$WHEEL") ($(du -h "$WHEEL" | cut -f1))"
else
  cat "$WORK/build.log" >>"$DETAIL"
  note "== wheel build: FAILED ($((SECONDS - t0))s)"; tail -n 40 "$WORK/build.log" | sed 's/^/   | /' | tee -a "$LOG"
  exit 1
fi
KIND=cu; [ "$DEVICE" = cpu ] && KIND=cpu
case $(basename "$WHEEL") in
  diffkfc-*+${KIND}*torch*.whl) ;;
  *) note "== wheel name: FAILED, no +${KIND}...torchX.Y local version in $(basename "$WHEEL")"; FAILED=1 ;;
esac

# 2. A clean environment with the wheel.
VENV=$WORK/venv
export VENV WORK DEVICE
if "$PY" -m venv --system-site-packages "$VENV" >>"$DETAIL" 2>&1; then
  INSTALL=("$VENV/bin/python" -m pip install)
else  # no ensurepip in the image: a venv without pip, filled by this python's pip
  rm -rf "$VENV"
  "$PY" -m venv --system-site-packages --without-pip "$VENV" || { note "== venv: FAILED"; exit 1; }
  INSTALL=("$PY" -m pip install --prefix "$VENV")
fi
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  # $PY is itself a virtual environment (not the image's python): its packages, after the
  # venv's own, through a path entry (its .pth files, e.g. an editable install, stay off).
  "$PY" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])" \
    >"$("$VENV/bin/python" -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/_diffkfc_deps.pth"
  note "   torch from $PY's site-packages (a path entry in the venv)"
fi
section "install"
"${INSTALL[@]}" --no-deps --no-index --quiet "$WHEEL" >>"$DETAIL" 2>&1 \
  || { note "== wheel install: FAILED"; exit 1; }
note "== wheel install: ok into $VENV"
for dep in numpy safetensors tqdm; do  # the wheel's dependencies, from the image (--no-deps)
  "$VENV/bin/python" -c "import $dep" 2>/dev/null || note "   missing dependency in the image: $dep (the steps below that need it fail)"
done

# 3. Versions, build_info() and every CUDA backend against the reference (from a directory
# outside the checkout, so that the wheel is what is imported).
mkdir -p "$WORK/run" && cd "$WORK/run"
section "smoke: scripts/wheel_smoke.py --device $DEVICE"
if "$VENV/bin/python" "$ROOT/scripts/wheel_smoke.py" --prefix "$VENV" --device "$DEVICE" >"$WORK/smoke.out" 2>&1; then
  note "== wheel smoke (every compiled backend on $DEVICE vs reference, forward + backward): ok"
else
  FAILED=1; note "== wheel smoke: FAILED"; tail -n 30 "$WORK/smoke.out" | sed 's/^/   | /' | tee -a "$LOG"
fi
cat "$WORK/smoke.out" >>"$DETAIL"
"$VENV/bin/python" - <<'EOF' 2>&1 | tee -a "$LOG"
import importlib.metadata, torch, diffkfc, diffkfc.ops as ops
print("diffkfc", importlib.metadata.version("diffkfc"), "from", diffkfc.__file__)
print("torch", torch.__version__, "cuda", torch.version.cuda, "device", torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none")
print("build_info:", ops.build_info())
print("backends (cuda):", ops.available_backends("cuda"))
EOF

# 4. tests/ops from the installed wheel.
mkdir -p "$WORK/run/tests"
cp "$ROOT/tests/conftest.py" "$WORK/run/tests/"
cp -r "$ROOT/tests/ops" "$WORK/run/tests/ops"
rm -f "$WORK/run/tests/ops/test_cuda_build.py"
cat >"$WORK/run/pytest.ini" <<'EOF'
[pytest]
addopts = -ra --import-mode=importlib -p no:cacheprovider
markers =
    gpu: needs a CUDA device
    slow: longer tests
EOF
KSEL=()
[ -n "${GPU_CHECK_K-not cpu}" ] && KSEL=(-k "${GPU_CHECK_K-not cpu}")
t1=$SECONDS
section "tests: python -m pytest -q tests/ops ${KSEL[*]} $*  (in $WORK/run)"
timeout --signal=INT --kill-after=20 "${WHEEL_TEST_S:-300}" "$VENV/bin/python" -m pytest -q tests/ops "${KSEL[@]}" "$@" \
  >"$WORK/tests.log" 2>&1
rc=$?
cat "$WORK/tests.log" >>"$DETAIL"
if [ $rc -eq 0 ]; then note "== wheel tests: ok ($((SECONDS - t1))s)"; else FAILED=1; note "== wheel tests: FAILED rc=$rc ($((SECONDS - t1))s)"; tail -n 40 "$WORK/tests.log" | sed 's/^/   | /'; fi
note "   wheel tests: $(grep -E '(passed|failed|error)' "$WORK/tests.log" | tail -n 1)"

# 5. One guided sampling call on the GPU: a plain motion, then one from its keyframes with
# keyframe, text and transition guidance.
t1=$SECONDS
section "guided sample"
timeout --signal=INT "${WHEEL_SAMPLE_S:-180}" bash -c '
  "$VENV/bin/diffkfc" sample --text "a person walks forward" --length 60 --sampler ddim --steps 10 \
    --formats npz --seed 1 --device "$DEVICE" --quiet --out "$WORK/run/plain" &&
  "$VENV/bin/diffkfc" sample --text "a person walks forward" --length 60 --sampler ddim --steps 10 \
    --keyframes "$WORK/run/plain/sample.npz:0,30,59" --kf-scale 2.5 --text-scale 1.5 --tg-scale 100 \
    --formats npz --seed 2 --device "$DEVICE" --quiet --out "$WORK/run/guided" &&
  ls -l "$WORK/run/guided"' >"$WORK/sample.log" 2>&1
rc=$?
cat "$WORK/sample.log" >>"$DETAIL"
if [ $rc -eq 0 ]; then note "== wheel guided sample: ok ($((SECONDS - t1))s)"; else FAILED=1; note "== wheel guided sample: FAILED rc=$rc"; tail -n 30 "$WORK/sample.log" | sed 's/^/   | /'; fi

cd "$ROOT"
rm -rf "$WORK"
note "== wheel check total $((SECONDS - t0))s; $([ $FAILED -eq 0 ] && echo 'ALL OK' || echo 'SOME STEPS FAILED')"
exit $FAILED
