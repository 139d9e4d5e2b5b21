"""The wall-clock of each phase of a truss-train run as the host sees it (a phase's GPU work counts
where it is waited for). Usage, from the repository root, with truss-train's flags:

    python3 docs/sessions/phase_times.py --case 3 --num-envs 4096 --device cuda --iterations 100 --quiet --out runs/p
"""

import collections
import runpy
import sys
import time

T0 = time.time()
TOTAL_S, CALLS, FIRST = collections.defaultdict(float), collections.Counter(), {}


def timed(owner, name: str, label: str) -> None:
    """owner.name, its every call's time added to label's."""
    inner = getattr(owner, name)

    def call(*args, **kwargs):
        start = time.time()
        try:
            return inner(*args, **kwargs)
        finally:
            took = time.time() - start
            TOTAL_S[label] += took
            CALLS[label] += 1
            FIRST.setdefault(label, (start - T0, took))

    setattr(owner, name, call)


def main() -> None:
    import rsl_rl.utils.logger as rsl_logger

    from train.ppo import device_eval, device_loop, runner, trainer

    print(f"imports done at {time.time() - T0:.2f} s", flush=True)
    for owner, name, label in (
        (trainer.Trainer, "make_env", "make_env"),
        (device_loop.TrainingStream, "__init__", "TrainingStream"),
        (runner.TrussRunner, "__init__", "runner init"),
        (device_eval.DeviceEvaluation, "__init__", "DeviceEvaluation init"),
        (device_eval.SectionEpisodeKernel, "run", "kernel.run"),
        (trainer.Trainer, "evaluate_current", "evaluate_current"),
        (device_loop.DeviceLearner, "iterate", "iterate"),
        (device_loop.DeviceLearner, "_read_rollout", "read_rollout"),
        (rsl_logger.Logger, "log", "rsl-rl logger.log"),
        (trainer.TrainingHooks, "after_iteration", "after_iteration"),
        (trainer.Trainer, "keep_best", "keep_best"),
        (trainer.Trainer, "append_history", "append_history"),
        (trainer.Trainer, "save_latest", "save_latest"),
        (trainer.Trainer, "finish", "finish"),
    ):
        timed(owner, name, label)
    sys.argv = ["truss-train", *sys.argv[1:]]
    try:
        runpy.run_module("train.commands.truss_train", run_name="__main__")
    except SystemExit:
        pass
    print(f"end at {time.time() - T0:.2f} s")
    print(f"{'phase':24} {'first at s':>10} {'first s':>8} {'calls':>6} {'total s':>8} {'mean ms':>8}")
    for k, total in TOTAL_S.items():
        at, took = FIRST[k]
        print(f"{k:24} {at:10.2f} {took:8.3f} {CALLS[k]:6d} {total:8.3f} {1e3 * total / CALLS[k]:8.2f}")


if __name__ == "__main__":
    main()
