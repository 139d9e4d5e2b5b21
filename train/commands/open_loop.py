"""The open-loop baseline's schedules (envs/controllers/section_baselines.py), not installed as a command:

    python3 -m train.commands.open_loop optimize --v-latch 0.02 --out assets/baselines/open_loop_nominal.csv
    python3 -m train.commands.open_loop optimize --v-latch V2 --start THAT.csv --out ...   (walking V down)
    python3 -m train.commands.open_loop sweep [--json F]

writes the optimized open-loop schedule (`t_s,torque_nm`, the format of `truss-rollout
--torque-csv`); `truss-eval --baseline open-loop` reads it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from envs.controllers.section_baselines import OPEN_LOOP_FILE, lowest_latch_velocity, optimize_open_loop, read_schedule
from kernels.geometry import SECTION_FILE
from train.cli import UsageError, atomic_write, check_distinct, check_writable, init_warp, run_main


def write_schedule(path, torque_nm, control_dt_s: float) -> None:
    with atomic_write(path) as f:
        f.write("t_s,torque_nm\n")
        for k, u in enumerate(torque_nm):
            f.write(f"{k * control_dt_s:.2f},{u:.9g}\n")


def _body(argv):
    p = argparse.ArgumentParser(
        prog="python3 -m train.commands.open_loop",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "command",
        choices=("optimize", "sweep"),
        help="optimize: one schedule at --v-latch; sweep: ever lower latch velocities",
    )
    p.add_argument("--out", default=str(OPEN_LOOP_FILE), help="optimize: the schedule's CSV (t_s,torque_nm)")
    p.add_argument("--v-latch", type=float, default=0.02, help="optimize: the latch velocity [rad/s] at t_d")
    p.add_argument("--maxiter", type=int, default=100)
    p.add_argument(
        "--start",
        default=None,
        help="optimize: the first guess, a t_s,torque_nm CSV (default: the nominal tracking controller's torques)",
    )
    p.add_argument("--json", default=None, help="sweep: write the results (without the schedules) as JSON")
    args = p.parse_args(argv)
    if args.maxiter < 1:
        raise UsageError(f"--maxiter must be >= 1, got {args.maxiter}")
    if not (math.isfinite(args.v_latch) and args.v_latch > 0):
        raise UsageError(f"--v-latch must be finite and > 0, got {args.v_latch!r}")
    start = read_schedule(args.start) if args.start else None
    if args.command == "optimize":
        check_writable(args.out, "--out")
    if args.json:
        check_writable(args.json, "--json")
    outputs = {"--out": args.out if args.command == "optimize" else None, "--json": args.json}
    check_distinct(outputs, {"--start": args.start, "the section file": SECTION_FILE})
    from kernels.geometry import load_section

    init_warp()  # the optimizer's rollouts run the kernels: without Warp's CUDA-driver line on a CPU machine
    g = load_section()
    if args.command == "sweep":
        results = lowest_latch_velocity(g, maxiter=args.maxiter)
        if args.json:
            with atomic_write(args.json) as f:
                json.dump([{k: v for k, v in r.items() if k != "torque_nm"} for r in results], f, indent=1)
        return
    r = optimize_open_loop(g, args.v_latch, maxiter=args.maxiter, start_nm=start)
    print(
        f"latch {r['t_latch_s']:.5f} s at {r['latch_velocity_rad_s']:.6f} rad/s ({r['iterations']} SLSQP "
        f"iterations, {r['seconds']:.0f} s; {r['message']})"
    )
    if abs(r["t_latch_s"] - g.deploy_time_s) > 1e-3 or abs(r["latch_velocity_rad_s"] / args.v_latch - 1) > 0.01:
        raise UsageError(
            f"the optimizer did not meet t_latch = {g.deploy_time_s} s at {args.v_latch} rad/s; nothing written"
        )
    write_schedule(args.out, r["torque_nm"], g.control_dt_s)
    print(f"wrote {args.out}")


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    sys.exit(main())
