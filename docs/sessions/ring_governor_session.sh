#!/usr/bin/env bash
# One GPU session for the ring's trained controller (docs/results/ring-2026-12.md, "Residuals over the governor
# over the governor"), run from the repository root with the packages installed; results in $OUT.
#   WHAT=train  bash docs/sessions/ring_governor_session.sh   # the residual over the governor, M = 24, then
#                                                    # it and the governor alone on 100 rings per friction
#   DESIGN=m8-governor WHAT=train ...                # the same for assets/ring-control/m8-governor.toml
#   WHAT=limits bash docs/sessions/ring_governor_session.sh   # each design's open-loop limit at 0.0005, 0.001 and
#                                                    # 0.0015 N m s, +-10 % per hinge (truss-search)
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=${WARP_CACHE_PATH:-$HOME/.warp_cache}
OUT=${OUT:-out}; WHAT=${WHAT:-train}; DESIGN=${DESIGN:-m24-governor}; ENVS=${ENVS:-4096}; TRAIN_S=${TRAIN_S:-400}; GENS=${GENS:-60}
DEV=${DEV:-cuda}; JOBS=${JOBS:-15}
mkdir -p "$OUT" runs/gov
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
RINGS="--rings-per-friction 100 --hinge-scatter 0.1 --capstan-mu-scale 0.7,1.3"
POP="--friction-nms 0.0005,0.0006,0.0007,0.0008,0.0009,0.001,0.0011,0.0012,0.0013,0.0014,0.0015"
case $WHAT in
  train)
    python3 -m train.commands.truss_train --structure ring --case 3 --ring-control "assets/ring-control/$DESIGN.toml" \
        --num-envs "$ENVS" --device "$DEV" --iterations 100000 --time-limit-s "$TRAIN_S" \
        --set runner.eval_interval=10 --out "runs/gov/$DESIGN" > "$OUT/train.log" 2>&1
    cp "runs/gov/$DESIGN/history.csv" "runs/gov/$DESIGN/summary.json" "$OUT/" 2>/dev/null
    cp -r "runs/gov/$DESIGN/exported" "$OUT/exported" 2>/dev/null
    P=runs/gov/$DESIGN/exported/policy.pt
    python3 -m train.commands.truss_eval --structure ring --policy $P $RINGS --json "$OUT/eval-trained.json" > "$OUT/eval-trained.log" 2>&1 &
    python3 -m train.commands.truss_eval --structure ring --policy $P $POP --rings-per-friction 10 --hinge-scatter 0.1 \
        --capstan-mu-scale 0.7,1.3 --json "$OUT/pop-trained.json" > "$OUT/pop-trained.log" 2>&1 &
    wait
    grep -v "Warn\|torchvision\|cls.__new" "$OUT/train.log" | tail -n 12
    for f in eval-trained pop-trained; do echo "== $f"; tail -n 13 "$OUT/$f.log"; done ;;
  limits)
    for m in 1 2 4 8 24; do
      g=capstan; [ "$m" = 24 ] && g=uniform
      sed -e "s/^motors = 1 /motors = $m /" -e "s/^grading = \"uniform\"/grading = \"$g\"/" assets/ring.toml \
          > runs/gov/m$m-$g.toml
      for c in 0.0005 0.001 0.0015; do
        echo "python3 -m train.commands.truss_search --device $DEV --ring-file runs/gov/m$m-$g.toml --profiles shared --knots 16 \
            --generations $GENS --popsize 24 --ensemble 16 --friction-nms $c --friction-spread 0 \
            --hinge-scatter 0.1 --eval-rings 100 --print-every 10 \
            --csv $OUT/limit-m$m-c$c.csv --json $OUT/limit-m$m-c$c.json > $OUT/limit-m$m-c$c.log 2>&1"
      done
    done | xargs -P "$JOBS" -I{} bash -c "{}"
    for f in "$OUT"/limit-*.log; do echo "== $f"; grep -v Warn "$f" | tail -n 2; done ;;
esac
