set -u
export PYTHONPATH=$HOME/site:$PWD PYTHONUNBUFFERED=1 WARP_CACHE_PATH=$HOME/wcache
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
timeout 200 python3 .gpu/probe.py 2>&1 | grep -v Warning
python3 -X importtime -c "import train.train" 2> $OUT/importtime.txt; sort -t'|' -k2 -n $OUT/importtime.txt | tail -25
(time python3 -m train.train --help > /dev/null) 2>&1 | grep real
python3 -m train.bench --device cuda --structure training --sizes 4096,65536 --iterations 10 --repeats 3 2>&1 | tail -4
/usr/bin/time -f "%e s wall" python3 -m train.train --case 3 --num-envs 4096 --device cuda --iterations 300 --until-success --quiet --out /tmp/r1 2>&1 | tail -4
