#!/usr/bin/env bash
# Build a diffkfc wheel for the torch of this environment (README "Wheels"):
#
#     bash scripts/build_wheel.sh [--cpu] [--sdist] [--out DIR]
#
# The wheel is versioned for its torch / CUDA pair (0.1.0+cu130torch2.11, 0.1.0+cputorch2.13)
# and runs only with that torch minor version (diffkfc.ops warns, or with
# DIFFKFC_REQUIRE_EXT=1 fails, on any other). Where torch has CUDA and nvcc is found, the
# CUDA kernels are built (no GPU needed); --cpu builds the CPU kernels only.
#
#   --cpu       CPU kernels only (DIFFKFC_FORCE_CPU=1)
#   --sdist     also build the source distribution (python -m build --sdist)
#   --out DIR   where the files go (default dist/)
#
# Environment: PYTHON (default python), MAX_JOBS (parallel compiles),
#   TORCH_CUDA_ARCH_LIST  default: those of 8.0 8.6 8.9 9.0 that torch's CUDA build
#                         supports, +PTX on the newest (so newer GPUs JIT-compile it);
#   DIFFKFC_CPU_ARCH      default x86-64-v2 (portable; "native" only for local builds);
#   DIFFKFC_LOCAL_VERSION default auto (the pair above); "" for a plain 0.1.0.
# Prints the path of the wheel last.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=dist
SDIST=0
CPU=0
while [ $# -gt 0 ]; do
  case $1 in
    --cpu) CPU=1 ;;
    --sdist) SDIST=1 ;;
    --out) OUT=$2; shift ;;
    -h|--help) sed -n '2,23p' "$0"; exit 0 ;;
    *) echo "build_wheel.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
  shift
done
mkdir -p "$OUT"

export DIFFKFC_LOCAL_VERSION=${DIFFKFC_LOCAL_VERSION-auto}
export DIFFKFC_CPU_ARCH=${DIFFKFC_CPU_ARCH:-x86-64-v2}
unset DIFFKFC_NO_EXT

TORCH_CUDA=$("$PY" -c "import torch; print(torch.version.cuda or '')")
if [ "$CPU" = 1 ] || [ -z "$TORCH_CUDA" ] || ! command -v nvcc >/dev/null; then
  [ "$CPU" = 1 ] || echo "build_wheel.sh: CPU wheel (torch CUDA: '${TORCH_CUDA:-none}', nvcc: $(command -v nvcc || echo none))" >&2
  export DIFFKFC_FORCE_CPU=1
  unset DIFFKFC_FORCE_CUDA TORCH_CUDA_ARCH_LIST
else
  export DIFFKFC_FORCE_CUDA=1
  unset DIFFKFC_FORCE_CPU
  if [ -z "${TORCH_CUDA_ARCH_LIST:-}" ]; then
    TORCH_CUDA_ARCH_LIST=$("$PY" - <<'EOF'
import re
import torch

CANDIDATES = ["8.0", "8.6", "8.9", "9.0"]
try:  # the architectures torch's CUDA build was compiled for (needs no GPU)
    flags = torch._C._cuda_getArchFlags() or ""
except Exception:
    flags = ""
have = {f"{m[:-1]}.{m[-1]}" for m in re.findall(r"(?:sm|compute)_(\d+)", flags)}
chosen = [a for a in CANDIDATES if a in have] or CANDIDATES
chosen[-1] += "+PTX"
print(";".join(chosen))
EOF
)
  fi
  export TORCH_CUDA_ARCH_LIST
  echo "build_wheel.sh: CUDA $TORCH_CUDA wheel for TORCH_CUDA_ARCH_LIST=$TORCH_CUDA_ARCH_LIST" >&2
fi

if [ "$SDIST" = 1 ]; then
  DIFFKFC_LOCAL_VERSION="" "$PY" -m build --sdist --no-isolation --skip-dependency-check --outdir "$OUT" . >&2
fi
"$PY" -m pip wheel --no-build-isolation --no-deps --no-index -w "$OUT" . >&2
ls -t "$OUT"/diffkfc-*.whl | head -n 1
