#!/usr/bin/env bash
# Train the shipped `small` model on the embedded DeepMimic data in <= 10-minute GPU calls
# (diffkfc/assets/pretrained/README.md), with the world-space keyframe loss ablation run
# beside it on the same GPU (two processes: the small model alone does not fill an H100).
#
#     bash scripts/gpu_train_shipped.sh [SECONDS]      # first call: new runs in runs/ship_w{1,0}
#     RESUME=1 bash scripts/gpu_train_shipped.sh [S]   # later calls on the same warm machine: --resume
#
# Needs .carry/deepmimic (diffkfc convert deepmimic --out .carry/deepmimic --embed minilm, with
# its MiniLM caption cache: the GPU image has no MiniLM; add --no-extra to reproduce the
# shipped run, which predates the extra clips, and leave it off to train on them too). Runs live in runs/ (git-ignored, so they stay
# on the warm machine between calls); $OUT gets the EMA weights of each run as fp16
# inference checkpoints (w1/, w0/), the logs and a summary.
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${OUT:-$ROOT/gpu_out}
SECS=${1:-460}
PY=${PYTHON:-python}
DATA=${DATA:-.carry/deepmimic}
mkdir -p "$OUT"
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1 TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a}
export MAX_JOBS=${MAX_JOBS:-16} DIFFKFC_FORCE_CUDA=1 HF_HUB_OFFLINE=1
if ! "$PY" -c "import diffkfc.ops as o, sys; sys.exit(0 if o.extension_status()['cuda_kernels'] else 1)" 2>/dev/null; then
  t0=$SECONDS; "$PY" setup.py build_ext --inplace >"$OUT/build.log" 2>&1 || { echo "build failed"; tail -30 "$OUT/build.log"; }
  echo "build: $((SECONDS - t0)) s"
fi
"$PY" -c "import diffkfc.ops as o, torch; print(torch.cuda.get_device_name(), o.extension_status())"

run() {  # run NAME WEIGHT
  local name=$1 w=$2 extra=()
  if [ "${RESUME:-0}" = 1 ]; then extra=(--resume "runs/$name"); else extra=(--data "$DATA" --out "runs/$name" --overwrite); fi
  timeout -s INT "$SECS" "$PY" -m diffkfc train "${extra[@]}" --preset small --batch-size 64 --lr 2e-4 \
    --max-steps 200000 --save-every 1000 --keep-last 1 --log-every 500 --num-workers 2 --kf-world-weight "$w" \
    >>"$OUT/train_$name.log" 2>&1
  echo "$name: exit $? after $(tail -1 "runs/$name/log.jsonl" 2>/dev/null | cut -c1-200)"
}
run ship_w1 1 & run ship_w0 0 & wait
for name in ship_w1 ship_w0; do
  CK=$(ls -d runs/$name/checkpoints/step-* 2>/dev/null | tail -1)
  [ -n "$CK" ] || { echo "$name: no checkpoint"; continue; }
  STEP=$(basename "$CK" | sed 's/step-0*//')
  "$PY" scripts/export_pretrained.py "$CK" "$OUT/${name#ship_}" --fp16 --model-id "diffkfc-deepmimic-small-$STEP" \
    --note "small preset, MiniLM text, placed keyframes, kf_world weight ${name#ship_w}, augment clips, lr 2e-4, batch 64, $STEP steps on $("$PY" -c 'import torch; print(torch.cuda.get_device_name())')" >/dev/null
  cp "runs/$name/log.jsonl" "$OUT/log_$name.jsonl"
  echo "$name: exported step $STEP"
done
