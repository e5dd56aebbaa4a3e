#!/usr/bin/env bash
# Multi-GPU check (one host, several GPUs): DDP training of the `paper` preset with NCCL,
# identical weights on every rank, then >= 1,000 sampling jobs sharded across the GPUs with
# every job written exactly once; training samples/s and sampling motions/s for 1 GPU and
# for all of them (scaling). Run from the repository root on the device machine:
#
#     bash scripts/multigpu_check.sh [DATA_DIR] [TRAIN_STEPS] [NUM_JOBS]
#
# DATA_DIR (default .carry/deepmimic) is a converted DeepMimic directory with its caption
# cache, carried from the CPU machine. Results go to $OUT (summary.txt, logs, JSON).
set -u -o pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
OUT=${OUT:-$ROOT/gpu_out}
DATA=${1:-.carry/deepmimic}
STEPS=${2:-300}
NJOBS=${3:-1000}
PY=${PYTHON:-python}
mkdir -p "$OUT"
# NVLink multicast stays off (device README): NCCL, PyTorch symmetric memory, NVSHMEM.
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
export PYTHONPATH=$ROOT${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0a} MAX_JOBS=${MAX_JOBS:-32} DIFFKFC_FORCE_CUDA=1
NGPU=$(nvidia-smi -L | wc -l)
SUMMARY=$OUT/summary.txt
: >"$SUMMARY"
FAILED=0
note() { echo "$*" | tee -a "$SUMMARY"; }
note "date $(date -u +%FT%TZ); $NGPU GPU(s): $(nvidia-smi --query-gpu=name --format=csv,noheader | sort | uniq -c | xargs)"

"$PY" setup.py build_ext --inplace >"$OUT/build.log" 2>&1 || { note "build FAILED"; FAILED=1; }
"$PY" -c "import diffkfc.ops as o; print('backends', o.available_backends('cuda'))" | tee -a "$SUMMARY"

# 1. DDP training, paper preset, NCCL; digests of every rank's weights must agree.
train() {  # train NPROC OUTDIR
  local cfg
  cfg=$(printf '{"data": "%s", "out": "%s", "preset": "paper", "batch_size": 64, "max_steps": %d, "save_every": %d, "log_every": 50}' \
    "$DATA" "$2" "$STEPS" "$STEPS")
  "$PY" -m torch.distributed.run --standalone --nproc_per_node="$1" -m diffkfc.training.digest "$cfg"
}
for n in 1 "$NGPU"; do
  [ "$n" = 1 ] && [ "$NGPU" = 1 ] && [ -d /tmp/ddp1 ] && continue
  rm -rf "/tmp/ddp$n"
  if timeout 420 bash -c "$(declare -f train); DATA=$DATA STEPS=$STEPS PY=$PY train $n /tmp/ddp$n" >"$OUT/train_$n.log" 2>&1; then
    "$PY" - "$n" "/tmp/ddp$n" <<'PYEOF' | tee -a "$SUMMARY" || FAILED=1
import json, sys
from pathlib import Path
n, out = int(sys.argv[1]), Path(sys.argv[2])
recs = [json.loads((out / f"rank{r}.json").read_text()) for r in range(n)]
same = all(r["model"] == recs[0]["model"] and r["ema"] == recs[0]["ema"] for r in recs)
logs = [json.loads(l) for l in (out / "log.jsonl").read_text().splitlines() if l.strip()]
sps = [l["samples_per_s"] for l in logs[1:]] or [logs[-1]["samples_per_s"]]
print(f"train paper x{n} GPU: step {recs[0]['step']}, identical weights on all ranks: {same}, "
      f"samples/s {sorted(sps)[len(sps) // 2]:.1f} (median of log intervals)")
sys.exit(0 if same else 1)
PYEOF
  else
    note "train x$n FAILED (see train_$n.log)"; tail -20 "$OUT/train_$n.log"; FAILED=1
  fi
done

# 2. Sharded sampling of NJOBS jobs with the trained paper checkpoint; each exactly once.
CK=$(ls -d /tmp/ddp"$NGPU"/checkpoints/step-* 2>/dev/null | tail -1)
"$PY" - "$NJOBS" /tmp/jobs.jsonl <<'PYEOF'
import json, sys
texts = ["a person walks forward", "a person runs", "a person jumps", "a person does a cartwheel",
         "a person dances", "a person kicks with the right leg", "a person turns left while walking"]
with open(sys.argv[2], "w") as fh:
    for i in range(int(sys.argv[1])):
        fh.write(json.dumps({"id": f"job{i:05d}", "text": texts[i % len(texts)], "length": 40 + (i * 37) % 157,
                             "seed": i}) + "\n")
PYEOF
for n in 1 "$NGPU"; do
  rm -rf "/tmp/samples$n"
  t0=$(date +%s.%N)
  timeout 420 "$PY" -m torch.distributed.run --standalone --nproc_per_node="$n" -m diffkfc.cli.sample \
    --checkpoint "$CK" --jobs /tmp/jobs.jsonl --out "/tmp/samples$n" --sampler ddim --steps 50 --formats npz \
    --batch-size 256 --no-progress >"$OUT/sample_$n.log" 2>&1 || { note "sample x$n FAILED"; tail -20 "$OUT/sample_$n.log"; FAILED=1; }
  t1=$(date +%s.%N)
  "$PY" - "$n" "/tmp/samples$n" "$NJOBS" "$t0" "$t1" <<'PYEOF' | tee -a "$SUMMARY" || FAILED=1
import collections, sys
from pathlib import Path
from diffkfc.sampling.jobs import read_manifest
n, out, njobs, t0, t1 = int(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
recs = read_manifest(out)
ids = collections.Counter(r["id"] for r in recs if r["status"] == "ok")
files = sorted(p.stem for p in out.glob("*.npz"))
ok = len(ids) == njobs and max(ids.values()) == 1 and len(files) == njobs and set(files) == set(ids)
print(f"sample x{n} GPU: {len(files)} files, {len(ids)} ok jobs, duplicates {sum(v > 1 for v in ids.values())}, "
      f"exactly once: {ok}; {njobs / (t1 - t0):.1f} motions/s wall (model load included)")
sys.exit(0 if ok else 1)
PYEOF
done
note "== $([ $FAILED -eq 0 ] && echo 'ALL OK' || echo 'SOME STEPS FAILED')"
exit $FAILED
