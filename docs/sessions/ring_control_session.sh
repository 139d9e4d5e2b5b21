#!/usr/bin/env bash
# Ring-controller training runs on one GPU, several designs at once (each its own process; the
# ring kernel at a few thousand rings leaves most of the GPU idle). Run from the repository root
# with the packages installed; logs and summaries land in $OUT (default ./out).
#   ITERS=400 ENVS=4096 bash docs/sessions/ring_control_session.sh FILE [FILE ...]
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=${WARP_CACHE_PATH:-$HOME/.warp_cache}
OUT=${OUT:-out}
mkdir -p "$OUT" runs
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
for f in "$@"; do
  name=$(basename "$f" .toml)
  python3 -m train.commands.truss_train --structure ring --case 3 --ring-control "$f" --num-envs "${ENVS:-4096}" --device cuda \
      --iterations "${ITERS:-400}" --set runner.eval_interval="${EVAL:-25}" ${EXTRA:-} --out "runs/rc-$name" \
      > "$OUT/rc-$name.log" 2>&1 &
done
wait
for f in "$@"; do
  name=$(basename "$f" .toml)
  echo "== $name"; grep -v "Warn\|torchvision\|cls.__new__" "$OUT/rc-$name.log" | tail -n 6
done
tar -cf "$OUT/rc.tar" runs/rc-*/summary.json runs/rc-*/history.csv runs/rc-*/exported 2>/dev/null
