#!/usr/bin/env bash
# Fine-tune the shipped S²Fusion and baseline on a GPU machine from the motion pack, within a
# time budget, resumably (docs/training.md, "On a GPU").
#
#   bench/gpu_train.sh OUT_DIR [python -m model.train_gpu flags, e.g. --minutes 6 --steps 500]
#
# Needs a python with torch and numpy (nothing else: no trimesh, no service stack) and the pack
# (PACK, default build/gpu/pack.npz, made by `make gpu-pack`). OUT_DIR is the run folder: run
# the same command again to continue. COPY_TO=DIR also copies what evaluation needs (the two
# checkpoints, their loss histories, the status and the log; not the optimizer state) into DIR.
set -euo pipefail

if [ $# -lt 1 ] || [ "${1#-}" != "$1" ]; then
  echo "usage: bench/gpu_train.sh OUT_DIR [model.train_gpu flags]" >&2
  exit 2
fi
out=$1
shift
case $out in /*) ;; *) out="$PWD/$out" ;; esac
cd "$(dirname "$0")/.."

py=${PYTHON:-$(command -v python3 || command -v python || true)}
if [ -z "$py" ]; then
  echo "gpu_train.sh: no python3 or python on PATH (set PYTHON)" >&2
  exit 2
fi
pack=${PACK:-build/gpu/pack.npz}
if [ ! -f "$pack" ]; then
  echo "gpu_train.sh: no motion pack at $pack: make it where the mocap cache is" \
    "(make gpu-pack) and bring build/gpu along with the working tree" >&2
  exit 2
fi
command -v nvidia-smi >/dev/null && nvidia-smi -L || echo "gpu_train.sh: no nvidia-smi"

export PYTHONUNBUFFERED=1
status=0
"$py" -m model.train_gpu --pack "$pack" --out "$out" "$@" || status=$?

if [ -n "${COPY_TO:-}" ] && [ -d "$out" ]; then
  mkdir -p "$COPY_TO"
  for f in s2fusion/s2fusion.pt baseline/baseline.pt status.json train_gpu.log; do
    if [ -f "$out/$f" ]; then cp "$out/$f" "$COPY_TO/"; fi
  done
  for kind in s2fusion baseline; do
    if [ -f "$out/$kind/history.jsonl" ]; then
      cp "$out/$kind/history.jsonl" "$COPY_TO/$kind.history.jsonl"
    fi
  done
fi
exit "$status"
