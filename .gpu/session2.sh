set -u
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=$HOME/wcache
T=python3
nvidia-smi --query-gpu=name --format=csv,noheader | tee $OUT/gpu.txt
echo "== case 3 device"; timeout 70 $T .gpu/stamp.py $T -m train.commands.truss_train --case 3 --num-envs 4096 --device cuda --iterations 400 --until-success --out /tmp/c3a > $OUT/c3a.txt 2>&1; grep -E "case 3|it 1/|it 2/|it 3/|warning|first success|exit|rror" $OUT/c3a.txt | head -8; cp /tmp/c3a/summary.json $OUT/c3a_summary.json 2>/dev/null
echo "== bench"; timeout 80 $T -m train.commands.truss_bench --device cuda --structure training --sizes 4096 --iterations 10 --repeats 3 --json $OUT/bench_training.json > $OUT/bench.txt 2>&1; tail -4 $OUT/bench.txt
