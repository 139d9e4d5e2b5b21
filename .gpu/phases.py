"""Per-phase times of one device-learner iteration (rollout graph, update graph, evaluation graph)
and of rsl-rl's, at N envs of the section (or --ring-control FILE rings)."""
import statistics, sys, time, contextlib, io
import torch
sys.path.insert(0, ".")
from train.ppo.bench import training_setup
from train.ppo.device_loop import DeviceLearner, TrainingStream
from rsl_rl.runners import OnPolicyRunner
n = int(sys.argv[1]); ring_control = sys.argv[2] if len(sys.argv) > 2 else None
def timed(fn, k=10):
    fn(); torch.cuda.synchronize(); ts = []
    for _ in range(k):
        t0 = time.perf_counter(); fn(); torch.cuda.synchronize(); ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1e3
stream = TrainingStream("cuda", "cuda:0")
env, cfg = training_setup(n, "cuda", "real", ring_control, "device")
with contextlib.redirect_stdout(io.StringIO()):
    runner = OnPolicyRunner(env, cfg, log_dir=None, device="cuda")
loop = DeviceLearner(runner, stream)
for it in range(3): loop.iterate(it)
r = timed(loop.rollout_graph.replay); u = timed(loop.update_graph.replay)
it_ms = timed(lambda: loop.iterate(0))
print(f"device learner, {n} envs{' of ' + ring_control if ring_control else ''}: rollout graph {r:.2f} ms, update graph {u:.2f} ms, whole iteration {it_ms:.2f} ms")
print(f"  -> {n * cfg['num_steps_per_env'] / it_ms * 1e3:.3e} env-steps/s")
