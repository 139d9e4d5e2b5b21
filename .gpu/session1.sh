set -u
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=$HOME/wcache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee $OUT/gpu.txt
python3 -c "import torch; print('torch', torch.__version__, 'register_generator_state', hasattr(torch.cuda.CUDAGraph, 'register_generator_state'))"
echo "== tests"; timeout 300 python3 -m pytest -q -p no:cacheprovider tests/rl/test_device_learner.py -k "cuda or graphed" 2>&1 | tail -40 | tee $OUT/tests.txt
echo "== phases"; timeout 120 python3 .gpu/phases.py 4096 2>&1 | tail -5; timeout 100 python3 .gpu/phases.py 65536 2>&1 | tail -3
echo "== case 3 device"; timeout 150 python3 .gpu/stamp.py python3 -m train.commands.truss_train --case 3 --num-envs 4096 --device cuda --iterations 300 --until-success --out /tmp/c3d > $OUT/c3d.txt 2>&1; grep -E "case 3|it 1/|it 2/|it 10/|first success|exit|rror" $OUT/c3d.txt | head -12; tail -3 $OUT/c3d.txt
echo "== case 3 device again (warm)"; timeout 100 python3 .gpu/stamp.py python3 -m train.commands.truss_train --case 3 --num-envs 4096 --device cuda --iterations 300 --until-success --out /tmp/c3e > $OUT/c3e.txt 2>&1; grep -E "case 3|it 1/|first success|exit" $OUT/c3e.txt | head -6
echo "== ring device 20 it"; timeout 200 python3 .gpu/stamp.py python3 -m train.commands.truss_train --structure ring --ring-control assets/ring-control/m24-damped.toml --case 3 --num-envs 4096 --device cuda --iterations 20 --out /tmp/rd > $OUT/rd.txt 2>&1; grep -E "it 1/|it 2/|it 10/|it 20/|exit|rror" $OUT/rd.txt | head; tail -2 $OUT/rd.txt
