#!/usr/bin/env bash
# One GPU session for the ring designs (docs/results/ring-2026-12.md): ring controllers trained with
# rsl-rl for some designs and the open-loop limits of every design on the target's population,
# all sharing the card, then every trained policy judged on 100 random rings per friction.
# Run from the repository root with the packages installed; results land in $OUT.
#   ITERS=120 GENS=80 bash docs/sessions/ring_designs_session.sh
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=${WARP_CACHE_PATH:-$HOME/.warp_cache}
DEV=${DEV:-cuda}; OUT=${OUT:-out}; ITERS=${ITERS:-400}; GENS=${GENS:-80}; ENVS=${ENVS:-4096}
TRAIN=${TRAIN:-"m1-capstan m4-capstan m24-uniform"}; SEARCH=${SEARCH:-"1 2 4 8 24"}
mkdir -p "$OUT" runs/designs
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
for d in $TRAIN; do
  python3 -m train.commands.truss_train --structure ring --case 3 --ring-control assets/ring-control/$d.toml --num-envs "$ENVS" \
      --device "$DEV" --iterations "$ITERS" --time-limit-s "${TRAIN_S:-360}" --set runner.eval_interval=20 --quiet --out runs/designs/rc-$d \
      > "$OUT/train-$d.log" 2>&1 &
done
for m in $SEARCH; do  # the target's population: friction 0.0005-0.0015 per ring, +-10 % per hinge, mu_p +-30 %
  g=capstan; [ "$m" = 24 ] && g=uniform
  sed -e "s/^motors = 1 /motors = $m /" -e "s/^grading = \"uniform\"/grading = \"$g\"/" assets/ring.toml \
      > runs/designs/m$m-$g.toml
  python3 -m train.commands.truss_search --device "$DEV" --ring-file runs/designs/m$m-$g.toml --profiles shared --knots 16 \
      --generations "$GENS" --popsize 24 --ensemble 16 --friction-nms 0.001 --friction-spread 0.5 \
      --hinge-scatter 0.1 --mu-spread 0.3 --eval-rings 100 --print-every 20 \
      --csv runs/designs/limit-m$m.csv --json runs/designs/limit-m$m.json > "$OUT/search-m$m.log" 2>&1 &
done
wait
for d in $TRAIN; do  # 100 random rings at each friction, +-10 % per hinge, mu_p +-30 %
  [ -f runs/designs/rc-$d/exported/policy.pt ] || continue
  python3 -m train.commands.truss_eval --structure ring --policy runs/designs/rc-$d/exported/policy.pt --device "$DEV" \
      --friction-nms 0.0005,0.001,0.0015 --rings-per-friction 100 --hinge-scatter 0.1 --capstan-mu-scale 0.7,1.3 \
      --json runs/designs/eval-$d.json > "$OUT/eval-$d.log" 2>&1 &
done
wait
tar -cf "$OUT/designs.tar" runs/designs/*.json runs/designs/*.csv runs/designs/rc-*/summary.json \
    runs/designs/rc-*/history.csv runs/designs/rc-*/exported 2>/dev/null
for m in $SEARCH; do echo "== limit M=$m"; grep -v Warn "$OUT/search-m$m.log" | tail -n 3; done
for d in $TRAIN; do echo "== trained $d"; grep -v "Warn\|torchvision\|cls.__new" "$OUT/train-$d.log" | tail -n 4
  grep -A5 "ok %" "$OUT/eval-$d.log" 2>/dev/null; done
