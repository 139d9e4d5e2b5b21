#!/usr/bin/env bash
# The chosen design (a motor and a hinge damper at every section) on rings of 24, 48 and 96
# sections under its governor, on the CPU: the target's population at t_d = 10 s, and the shortest
# deployment time per friction (t_d from 10 s down to 5 s). Run from the repository root with the
# packages installed; results land in $OUT (default ./out); bigger_rings_table.py prints the tables.
#   OUT=docs/results/bigger-rings-2026-12-25 bash docs/sessions/bigger_rings.sh
set -uo pipefail
export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=${WARP_CACHE_PATH:-$PWD/.warp_cache}
OUT=${OUT:-out}
SIZES=${SIZES:-24 48 96}
mkdir -p "$OUT"
population="--friction-nms 0.0005,0.0006,0.0007,0.0008,0.0009,0.001,0.0011,0.0012,0.0013,0.0014,0.0015"
spread="--rings-per-friction 10 --hinge-scatter 0.1 --capstan-mu-scale 0.7,1.3"
declare -A designs=([24]=assets/ring-control/m24-damped.toml [48]=assets/ring-control/m48-damped.toml
                    [96]=assets/ring-control/m96-damped.toml)
for n in $SIZES; do
  design=${designs[$n]}
  /usr/bin/time -f "%e s" -o "$OUT/governor-m$n-population.time" python3 -m train.commands.truss_eval --structure ring \
      --governor --ring-control "$design" $population $spread --json "$OUT/governor-m$n-population.json" \
      > "$OUT/governor-m$n-population.txt" 2>&1
  for td in 9 8 7 6 5; do
    python3 -m train.commands.truss_eval --structure ring --governor --ring-control "$design" --deploy-time-s $td \
        --friction-nms 0.0005,0.001,0.0015 $spread --json "$OUT/governor-m$n-td$td.json" > "$OUT/governor-m$n-td$td.txt" 2>&1
  done
  echo "m$n done"
done
# the 48-section governor's probes at three frictions: told the friction; without the hinges' scatter
# and mu_p's; with a lower aim (v_end_rad_s, over m48-damped.toml by its base key)
probe() {  # name, then truss-eval's flags
  local name=$1; shift
  python3 -m train.commands.truss_eval --structure ring --governor --friction-nms 0.0005,0.001,0.0015 \
      --rings-per-friction 10 "$@" --json "$OUT/probe-m48-$name.json" > "$OUT/probe-m48-$name.txt" 2>&1
}
probe told --ring-control assets/ring-control/m48-damped.toml --governor-told $spread
probe no-scatter --ring-control assets/ring-control/m48-damped.toml
for v in 0.02 0.01; do
  printf 'base = "%s"\n\n[governor]\nv_end_rad_s = %s\n' "$PWD/assets/ring-control/m48-damped.toml" $v > "$OUT/m48-v-end-$v.toml"
  probe v-end-$v --ring-control "$OUT/m48-v-end-$v.toml" $spread
done
# the symmetric limit (truss-limit) of each ring with its design's dampers, and with m24's: assets/ring.toml
# with [hinges] damper_nms (and, for 96 sections, [integration] substeps) set as the design sets them
limit() {  # sections damper substeps
  sed "s/^damper_nms = [0-9.e-]*/damper_nms = $2/; s/^substeps = [0-9]*/substeps = $3/" assets/ring.toml > "$OUT/ring-damper-$2.toml"
  python3 -m train.commands.truss_limit --ring-file "$OUT/ring-damper-$2.toml" --sections "$1" \
      --friction-nms 0.00045,0.0005,0.001,0.0015 > "$OUT/limit-m$1-damper-$2.txt" 2>&1
}
limit 24 0.0003 1; limit 48 0.0003 1; limit 96 0.0003 1; limit 48 0.0025 1; limit 96 0.015 4
python3 docs/sessions/bigger_rings_table.py "$OUT"
