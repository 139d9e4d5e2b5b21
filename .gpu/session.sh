# one GPU call after the wheels are in place: checks, then measurements, most important first
set -u
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=$HOME/wcache
T=python3
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
$T -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__, 'register_generator_state', hasattr(torch.cuda.CUDAGraph, 'register_generator_state'))"
echo "== phases 4096"; timeout 120 $T .gpu/phases.py 4096 > $OUT/phases.txt 2>&1; tail -4 $OUT/phases.txt
echo "== cuda tests"; timeout 100 $T -m pytest -q -x -p no:cacheprovider tests/rl/test_device_learner.py -k "cuda or graphed" > $OUT/tests.txt 2>&1; grep -E "passed|failed|Error|error" $OUT/tests.txt | tail -6
echo "== case 3 device"; for r in a b; do timeout 50 $T .gpu/stamp.py $T -m train.commands.truss_train --case 3 --num-envs 4096 --device cuda --iterations 400 --until-success --out /tmp/c3$r > $OUT/c3$r.txt 2>&1; grep -E "case 3|first success|exit|rror" $OUT/c3$r.txt | head -5; done
cp /tmp/c3a/summary.json $OUT/c3a_summary.json 2>/dev/null; cp /tmp/c3b/summary.json $OUT/c3b_summary.json 2>/dev/null
echo "== bench"; timeout 150 $T -m train.commands.truss_bench --device cuda --structure training --sizes 4096,65536 --iterations 10 --repeats 3 --json $OUT/bench_training.json > $OUT/bench.txt 2>&1; tail -5 $OUT/bench.txt
echo "== ring device"; timeout 110 $T .gpu/stamp.py $T -m train.commands.truss_train --structure ring --ring-control assets/ring-control/m24-damped.toml --num-envs 4096 --device cuda --iterations 20 --out /tmp/rd > $OUT/rd.txt 2>&1; grep -E "ring|it 1/|it 2/|it 10/|it 20/|exit|rror" $OUT/rd.txt | tail -6
echo "== case 3 rsl-rl"; timeout 60 $T .gpu/stamp.py $T -m train.commands.truss_train --case 3 --num-envs 4096 --device cuda --iterations 400 --until-success --quiet --out /tmp/c3s --set 'runner.learner="rsl-rl"' > $OUT/c3s.txt 2>&1; grep -E "case 3|first success|exit" $OUT/c3s.txt | head -4
