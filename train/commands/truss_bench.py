"""truss-bench: env-steps/s of the batched section kernel beside plain torch, and of the ring.

    truss-bench [--device cuda] [--sizes 4096,65536,1048576,16777216] [--steps 50] [--repeats 5]
    truss-bench --structure ring [--device cuda] [--sizes 4096,65536] [--sections 24] [--deployment]
                [--ring-kernels serial,lanes]
    truss-bench --structure training [--ring-control assets/ring-control/m24-uniform.toml] [--iterations 10]
                [--repeats 5]

Both implementations integrate the same equations with the same RK4 substeps; each timing runs
`steps` control steps from a fresh state (one CUDA graph of them on cuda, after a warm-up), is
synchronized before the clock is read, and the median of `repeats` is reported. The torque is
light (5% of u_max) so that no env latches inside the timed window: a latched env does no work
and would inflate the figure. Training: the median of `repeats` timings of `iterations` PPO
iterations each (collection and update), after 2 of warm-up. The table is printed last.

torch, rsl-rl, Warp and the envs are imported where used: the flags are checked, and a bad
one refused, before they load.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
from pathlib import Path

from kernels.geometry import SECTION_FILE
from train.cli import (
    UsageError,
    atomic_write,
    check_device,
    check_device_name,
    check_distinct,
    check_flags_apply,
    check_writable,
    claim_outputs,
    parse_int_list,
    run_main,
)
from train.ppo.bench import LEARNERS, SPREAD_WARNING, bench_training
from train.structures import get_structure

RING_KERNELS = ("serial", "lanes")  # kernels.ring.model.STEP_KERNELS
MAX_ENVS = 1 << 26  # 67M envs: 2 GB of state, the most one GPU is asked to hold here


def _device_name(device):
    if device.startswith("cuda"):
        import torch

        return torch.cuda.get_device_name(torch.device(device))
    return f"{platform.processor() or platform.machine()} CPU ({os.cpu_count()} cores)"


MAX_STEPS = 100_000  # control steps per timing: 1.4 hours of deployment, far past any episode
MAX_REPEATS = 1000
MAX_ITERATIONS = 10_000


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="truss-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--structure",
        choices=("section", "ring", "training"),
        default="section",
        help="section kernel, ring kernel, or end-to-end PPO training throughput",
    )
    p.add_argument("--iterations", default="10", help="training: timed PPO iterations")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--sizes", default=None, help="comma-separated env (or ring) counts")
    p.add_argument("--sections", default="24", help="ring: sections per ring")
    p.add_argument("--steps", default=None, help="control steps per timing (default 50 on cuda, 10 on cpu)")
    p.add_argument("--repeats", default="5")
    p.add_argument("--no-torch", action="store_true", help="skip the torch baseline")
    p.add_argument(
        "--deployment",
        action="store_true",
        help="ring: also time whole deployments (an episode from the fold at 0.3 N per motor, latches included)",
    )
    p.add_argument(
        "--ring-kernels",
        default=None,
        help="ring: step kernels to time, side by side: serial (a thread per ring), lanes (a block per ring, "
        "a lane per section); default both on cuda, serial on cpu",
    )
    p.add_argument(
        "--ring-control",
        default=None,
        help="training: the ring env of this ring-control file (assets/ring-control/) instead of the section env",
    )
    p.add_argument(
        "--learners",
        default="rsl-rl,device",
        help="training: the PPO iterations to time, side by side: rsl-rl (its own loop), device (train/ppo/"
        "device_loop.py; CUDA graphs on cuda); default both",
    )
    p.add_argument("--json", default=None, help="also write the results here")
    return p


# The flags each --structure reads of those that are not shared; any other is refused in one line.
_READS = {
    "section": {"steps", "no_torch"},
    "ring": {"steps", "sections", "deployment", "ring_kernels"},
    "training": {"iterations", "ring_control", "learners"},
}
_MODE_NAMES = {s: f"--structure {s}" for s in _READS}


def _whole(text, name: str, low: int, high: int) -> int:
    """One whole number in [low, high]: '1.5', '1e3', '0_5' and '3,4' are refused, not rounded."""
    values = parse_int_list(text, name, low, high)
    if len(values) != 1:
        raise UsageError(f"{name} must be one whole number, got {text!r}")
    return values[0]


def _names(text, known, flag: str) -> list[str]:
    """A comma-separated list of distinct names of `known`."""
    names = [t.strip() for t in str(text).split(",")]
    for name in names:
        if name not in known:
            raise UsageError(f"{flag} takes {' and '.join(known)}, got {name!r}")
    if len(set(names)) != len(names):
        raise UsageError(f"{flag} names one twice: {text!r}")
    return names


def _ring_kernels(text, kind: str) -> list[str]:
    """The ring step kernels to time: both on cuda, the thread per ring on the CPU (where the lanes
    run as cooperative fibers, for tests), unless named."""
    if text is None:
        return ["serial", "lanes"] if kind == "cuda" else ["serial"]
    names = [t.strip() for t in text.split(",")]
    for name in names:
        if name not in RING_KERNELS:
            raise UsageError(f"--ring-kernels takes {' and '.join(RING_KERNELS)}, got {name!r}")
    if len(set(names)) != len(names):
        raise UsageError(f"--ring-kernels names a kernel twice: {text!r}")
    return names


def _body(argv):
    parser = _parser()
    args = parser.parse_args(argv)
    check_flags_apply(parser, args, _READS, args.structure, _MODE_NAMES)
    device = check_device_name(args.device)  # whether the machine has it: below, after the flags
    kind = "cuda" if device.startswith("cuda") else "cpu"
    steps = 50 if kind == "cuda" else 10
    if args.steps is not None:
        steps = _whole(args.steps, "--steps", 1, MAX_STEPS)
    args.repeats = _whole(args.repeats, "--repeats", 1, MAX_REPEATS)
    args.iterations = _whole(args.iterations, "--iterations", 1, MAX_ITERATIONS)
    args.sections = _whole(args.sections, "--sections", 3, 256)
    sizes = parse_int_list(args.sizes, "--sizes", 1, MAX_ENVS) if args.sizes else None
    if sizes and args.structure == "ring" and max(sizes) * args.sections > MAX_ENVS:
        raise UsageError(
            f"--sizes {max(sizes)} rings of {args.sections} sections exceed {MAX_ENVS} sections "
            f"(the state one GPU is asked to hold here)"
        )
    args.ring_kernels = _ring_kernels(args.ring_kernels, kind)
    learners = _names(args.learners, LEARNERS, "--learners")
    if args.json:
        check_writable(args.json, "--json")
    check_distinct({"--json": args.json}, {"--ring-control": args.ring_control, "the section file": SECTION_FILE})
    if args.ring_control is not None and not Path(args.ring_control).is_file():
        raise UsageError(f"--ring-control file not found: {args.ring_control}")
    device = check_device(args.device)  # loads Warp (and torch for cuda): after every flag
    if args.ring_control is not None:
        from envs.ring_control import load_ring_control

        load_ring_control(args.ring_control)  # every key, before any work
    with claim_outputs({"--json": args.json}, "truss-bench"):
        _bench(args, device, steps, sizes, learners)


def _bench(args, device, steps, sizes, learners) -> None:
    rows = []
    header = (
        f"truss-bench {args.structure} on {_device_name(device)}, {datetime.date.today()}, {steps} steps, "
        f"median of {args.repeats}"
    )
    if args.structure == "training":
        env_name = "section env" if args.ring_control is None else "ring env"
        for n in sizes or [4096, 65536]:
            row = {"envs": n}
            for learner in learners:
                for kind, label in (("real", "env"), ("zero", "zero_cost_env")):
                    rate, spread = bench_training(
                        n, device, args.iterations, kind, args.ring_control, args.repeats, learner
                    )
                    row[f"{learner.replace('-', '_')}_{label}_steps_per_s"] = rate
                    if spread > SPREAD_WARNING:
                        print(
                            f"warning: {learner} on the {'zero-cost env' if kind == 'zero' else env_name} at {n} envs: "
                            f"the {args.repeats} timings spread {spread:.1f}-fold (max/min); the median is noise "
                            f"over so short a window: give more --iterations or --repeats",
                            file=sys.stderr,
                        )
            rows.append(row)
            print(f"  {n} envs done", flush=True)
        print(header.replace(f"{steps} steps", f"{args.iterations} PPO iterations"))
        if args.ring_control is not None:
            print(f"ring env of {args.ring_control}")
        cols = [(f"{k}_env_steps_per_s", f"{k} {env_name}") for k in (x.replace("-", "_") for x in learners)]
        cols += [(f"{k}_zero_cost_env_steps_per_s", f"{k} zero-cost") for k in (x.replace("-", "_") for x in learners)]
        print(f"{'envs':>10} " + " ".join(f"{title + ' steps/s':>27}" for _, title in cols))
        for r in rows:
            print(f"{r['envs']:>10} " + " ".join(f"{r[key]:>27.3e}" for key, _ in cols))
    else:
        rows, lines = get_structure(args.structure).bench(args, sizes, device, steps)
        print(header)
        print("\n".join(lines))
    if args.json:
        with atomic_write(args.json) as f:
            json.dump({"header": header, "rows": rows}, f, indent=1)


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
