#!/usr/bin/env bash
# The GPU measurements recorded in docs/benchmarks.md, in two self-contained parts (each under
# 10 minutes on one H100/H200). Run from the repository root with the packages installed;
# results land in $OUT (default ./out).
#   bash docs/sessions/gpu_session.sh bench   # CUDA tests; section, ring and training throughput
#   bash docs/sessions/gpu_session.sh train   # case 3 time to first success (4096 and 65536 envs), curriculum
#   bash docs/sessions/gpu_session.sh cases   # every case of Table 4 (both forms), curriculum, fine-tuning
#   bash docs/sessions/gpu_session.sh learner # the device learner: its CUDA tests, the training bench, case 3's first success
#   bash docs/sessions/gpu_session.sh ring-learner # the ring under the device learner: m24-damped's 150 iterations, its population
set -uo pipefail
export PYTHONPATH=${PYTHONPATH:+$PYTHONPATH:}$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=${WARP_CACHE_PATH:-$HOME/.warp_cache}
OUT=${OUT:-out}
mkdir -p "$OUT"
part=${1:-bench}

stamped() {  # run "$@", every line of its output stamped with the seconds since it started
  python3 - "$@" <<'PY'
import subprocess, sys, time
t0 = time.time()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
for line in p.stdout:
    print(f"{time.time() - t0:7.2f} s | {line.rstrip()}", flush=True)
print(f"{time.time() - t0:7.2f} s | exit {p.wait()}", flush=True)
PY
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"

if [ "$part" = bench ]; then
  python3 -m pytest -q -p no:cacheprovider tests/physics/test_section_cuda.py 2>&1 | tail -3
  python3 -m train.commands.truss_bench --device cuda --repeats 7 --json "$OUT/bench_section.json" > "$OUT/bench_section.txt" 2>&1
  python3 -m train.commands.truss_bench --device cuda --structure training --sizes 4096,65536 --iterations 10 \
      --json "$OUT/bench_training.json" > "$OUT/bench_training.txt" 2>&1
  python3 -m train.commands.truss_bench --device cuda --structure ring --sizes 4096,65536 --json "$OUT/bench_ring.json" \
      > "$OUT/bench_ring.txt" 2>&1
  tail -n 8 "$OUT"/bench_*.txt
fi

if [ "$part" = train ]; then
  mkdir -p runs
  python3 -m pytest -q -p no:cacheprovider tests/physics/test_section_cuda.py 2>&1 | tail -3
  for n in 4096 65536; do
    python3 -m train.commands.truss_train --case 3 --num-envs $n --device cuda --iterations 300 --until-success \
        --quiet --out runs/gpu-case3-$n > "$OUT/case3_until_success_$n.txt" 2>&1
  done
  python3 -m train.commands.truss_train --case 3 --num-envs "${CURR_ENVS:-65536}" --device cuda --iterations "${CURR_ITERS:-600}" \
      --quiet --friction-curriculum 0.0005,0.0015,200 --out runs/gpu-curriculum > "$OUT/curriculum.txt" 2>&1
  python3 -m train.commands.truss_eval --policy runs/gpu-curriculum/exported/policy.pt \
      --friction-nms 0.0005,0.00075,0.001,0.00125,0.0015 --json runs/gpu-curriculum/eval.json > "$OUT/curriculum_eval.txt" 2>&1
  tar -cf "$OUT/train.tar" runs/gpu-curriculum/eval.json runs/gpu-*/summary.json runs/gpu-*/history.csv runs/gpu-*/exported
  tail -n 6 "$OUT"/case3_until_success_*.txt "$OUT/curriculum.txt"
  cat "$OUT/curriculum_eval.txt"
fi

if [ "$part" = learner ]; then
  # docs/results/h200-2026-12-25/ (and h100-2026-12-25/): the device learner's CUDA tests, the bench beside rsl-rl's loop
  # and a zero-cost env, case 3 at two seeds with every log line stamped with the seconds since the
  # command started
  python3 -m pytest -q -p no:cacheprovider tests/rl/test_device_learner.py tests/physics/test_section_cuda.py 2>&1 | tail -3
  [ "${BENCH:-1}" = 1 ] && python3 -m train.commands.truss_bench --device cuda --structure training --sizes 4096,65536 \
      --iterations 10 --repeats 3 --learners rsl-rl,device --json "$OUT/bench_training.json" > "$OUT/bench_training.txt" 2>&1
  mkdir -p runs
  for seed in 0 1; do
    stamped python3 -m train.commands.truss_train --case 3 --num-envs 4096 --device cuda --iterations 600 \
        --until-success --seed $seed --out runs/gpu-case3-seed$seed > "$OUT/case3-4096-seed$seed.log" 2>&1
    cp runs/gpu-case3-seed$seed/summary.json "$OUT/case3-4096-seed$seed-summary.json"
    cp runs/gpu-case3-seed$seed/history.csv "$OUT/case3-4096-seed$seed-history.csv"
  done
  [ "${BENCH:-1}" = 1 ] && tail -n 5 "$OUT/bench_training.txt"
  for seed in 0 1; do head -n 3 "$OUT/case3-4096-seed$seed.log" | tail -n 2; grep -m1 "first success" "$OUT/case3-4096-seed$seed.log"; done
fi

if [ "$part" = ring-learner ]; then
  # the ring under the device learner: m24-damped at 4096 rings for 150 iterations, stamped, then
  # judged on the target's population (110 rings: 11 frictions x 10, hinge scatter, capstan mu)
  mkdir -p runs
  stamped python3 -m train.commands.truss_train --structure ring --ring-control assets/ring-control/m24-damped.toml \
      --num-envs 4096 --device cuda --iterations 150 --out runs/gpu-m24-damped > "$OUT/m24-damped-4096.log" 2>&1
  python3 -m train.commands.truss_eval --structure ring --policy runs/gpu-m24-damped/exported/policy.pt2 --device cuda \
      --friction-nms 0.0005,0.0006,0.0007,0.0008,0.0009,0.001,0.0011,0.0012,0.0013,0.0014,0.0015 --rings-per-friction 10 \
      --hinge-scatter 0.1 --capstan-mu-scale 0.7,1.3 --json "$OUT/m24-damped-4096-population.json" > "$OUT/m24-damped-4096-population.txt" 2>&1
  cp runs/gpu-m24-damped/summary.json "$OUT/m24-damped-4096-summary.json"
  cp runs/gpu-m24-damped/history.csv "$OUT/m24-damped-4096-history.csv"
  head -n 3 "$OUT/m24-damped-4096.log" | tail -n 2; tail -n 3 "$OUT/m24-damped-4096.log"; tail -n 6 "$OUT/m24-damped-4096-population.txt"
fi

if [ "$part" = cases ]; then
  # DEVICE=cpu ENVS=1024 JOBS=2 bash docs/sessions/gpu_session.sh cases   reproduces the table on a 2-core CPU
  DEVICE=${DEVICE:-cuda} ENVS=${ENVS:-4096} JOBS=${JOBS:-12} ITERS=${ITERS:-400}
  mkdir -p runs
  {
    for c in 1 2 3 6 7 8 9; do echo "case$c --case $c"; done
    for c in 3 6 7 8 9; do echo "case$c-paper --case $c --paper-form"; done
  } | xargs -P "$JOBS" -L 1 sh -c 'n=$0; python3 -m train.commands.truss_train "$@" --num-envs '"$ENVS"' --device '"$DEVICE"' \
        --iterations '"$ITERS"' --quiet --out runs/$n > runs/$n.log 2>&1'
  python3 -m train.commands.truss_train --case 3 --num-envs "${CURR_ENVS:-$((ENVS * 4))}" --device "$DEVICE" --iterations 800 --quiet \
      --friction-curriculum 0.0005,0.0015,300 --out runs/curriculum > runs/curriculum.log 2>&1
  for f in 0.0005 0.0015; do
    python3 -m train.commands.truss_train --case 3 --init-from runs/case3/model_best.pt --friction-nms $f --control-weight 0.5 \
        --num-envs 16 --iterations 150 --until-success --device cpu --quiet --out runs/finetune-$f \
        > runs/finetune-$f.log 2>&1 &
  done
  wait
  tar -cf "$OUT/cases.tar" runs/*.log runs/*/summary.json runs/*/history.csv runs/*/exported
  for d in runs/*/; do python3 - "$d" <<'PY'
import json, sys
s = json.load(open(sys.argv[1] + "summary.json"))
fs, t = s["first_success"], s.get("test", {}).get("deployments", [])
print(sys.argv[1], "first success:", fs and (fs["iteration"], round(fs["episodes"]), round(fs["wall_clock_s"], 1)),
      [(d["friction_nms"], round(d["t_latch_s"], 3), round(d["latch_velocity_rad_s"], 4)) for d in t])
PY
  done
fi
