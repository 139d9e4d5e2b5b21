"""truss-limit: the shortest deployment of the ring that latches gently, per friction.

    truss-limit [--friction-nms 0.0005,0.001,0.0015] [--v-end-rad-s 0.1] [--deploy-time-s 10]
                [--ring-file F] [--sections N] [--json FILE]

In the ring's symmetric mode (kernels/ring/symmetric.py; docs/model.md section 2.20) a cable that
can only pull cannot brake the whip of the opening ring, so every gentle deployment stays under
the coast limit. Per friction this prints the shortest deployment from rest at phi0 that latches
at <= --v-end-rad-s (full tension until the limit, then coasting on it), and then the lowest
friction whose shortest such deployment latches within --deploy-time-s + 0.5 s (the criterion's
tolerance), and the shortest t_d that every listed friction can keep. A design with hinge dampers
(`[hinges] damper_nms` of --ring-file) brakes by the friction plus the damper; the frictions here
are the hinges' own.

Torch is not needed; Warp (the ring kernel's diagnostics, on the CPU) is imported when the
numbers are checked.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

from envs.score import SUCCESS_TIME_TOL_S, SUCCESS_VELOCITY_RAD_S
from kernels.configfile import RING_FILE
from kernels.geometry import SECTION_FILE
from train.cli import (
    UsageError,
    atomic_write,
    check_distinct,
    check_writable,
    claim_outputs,
    default_input,
    parse_float,
    parse_float_list,
    run_main,
)
from train.schedule import MAX_SECTIONS


def _parse(argv):
    p = argparse.ArgumentParser(
        prog="truss-limit", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--friction-nms", default="0.0005,0.00075,0.001,0.00125,0.0015", help="hinge frictions [N m s]")
    p.add_argument(
        "--v-end-rad-s",
        default=str(SUCCESS_VELOCITY_RAD_S),
        help=f"the highest latch rate allowed [rad/s] (default {SUCCESS_VELOCITY_RAD_S:g}, the criterion's)",
    )
    p.add_argument("--deploy-time-s", default="10", help="the deadline t_d [s] (default 10)")
    p.add_argument("--ring-file", default=None, help="ring design (default assets/ring.toml)")
    p.add_argument("--sections", default=None, help="number of sections (default the ring file's)")
    p.add_argument("--json", default=None, help="write the results as JSON")
    return p.parse_args(argv)


def _body(argv):
    args = _parse(argv)
    frictions = parse_float_list(args.friction_nms, "--friction-nms")
    if min(frictions) <= 0 or max(frictions) > 0.05:
        bad = min(frictions) if min(frictions) <= 0 else max(frictions)
        raise UsageError(f"--friction-nms must lie in (0, 0.05] N m s, got {bad!r}")
    v_end = parse_float(args.v_end_rad_s, "--v-end-rad-s")
    if not (math.isfinite(v_end) and 0 < v_end <= 10):
        raise UsageError(f"--v-end-rad-s must lie in (0, 10], got {args.v_end_rad_s!r}")
    deadline = parse_float(args.deploy_time_s, "--deploy-time-s")
    if not (math.isfinite(deadline) and 0 < deadline <= 1000):
        raise UsageError(f"--deploy-time-s must lie in (0, 1000], got {args.deploy_time_s!r}")
    if args.ring_file and not Path(args.ring_file).is_file():
        raise UsageError(f"--ring-file not found: {args.ring_file}")
    sections = None
    if args.sections is not None:
        if not str(args.sections).strip().isdigit() or not 3 <= int(args.sections) <= MAX_SECTIONS:
            raise UsageError(f"--sections must be a whole number in [3, {MAX_SECTIONS}], got {args.sections!r}")
        sections = int(args.sections)
    if args.json:
        check_writable(args.json, "--json")
    inputs = default_input("--ring-file", args.ring_file, RING_FILE)
    check_distinct({"--json": args.json}, {**inputs, "the section file": SECTION_FILE})
    with claim_outputs({"--json": args.json}, "truss-limit"):
        _limit(args, frictions, v_end, deadline, sections)


def _limit(args, frictions, v_end, deadline, sections) -> None:
    from train.cli import init_warp

    init_warp()
    from envs.controllers.symmetric_limit import fastest_gentle_deployment, lowest_friction_on_time
    from kernels.geometry import load_section
    from kernels.ring import load_ring
    from kernels.ring.symmetric import symmetric_mode

    geometry = load_section()
    params = load_ring(args.ring_file or RING_FILE)
    if sections is not None:
        from kernels.ring import check_design

        ring_file = args.ring_file or RING_FILE
        try:  # RingParams' own checks (the motors must divide the sections), the design's on its section
            params = dataclasses.replace(params, sections=sections)
            check_design(params, geometry, f"--sections {sections} with {ring_file}")
        except ValueError as err:
            raise UsageError(
                f"--sections {sections} with {ring_file}: {err}" if "--sections" not in str(err) else str(err)
            ) from None
    mode = symmetric_mode(geometry, params)
    damper = params.hinge_damper_nms  # beside every hinge's friction: the mode is braked by both
    print(
        f"{params.sections}-section ring ({params.support}), T_max {params.tension_max_n:g} N, from rest at "
        f"{math.degrees(geometry.phi0_rad):g} deg, latching at <= {v_end:g} rad/s"
        + (f", a damper of {damper:g} N m s at every hinge:" if damper else ":")
    )
    print(f"{'friction N m s':>15} {'shortest s':>11} {'full pull to deg':>17} {'rate there rad/s':>17}")
    rows = []
    for c in frictions:
        d = fastest_gentle_deployment(mode, c + damper, v_end, geometry.phi0_rad)
        rows.append({**dataclasses.asdict(d), "friction_nms": c})
        print(f"{c:>15.5g} {d.time_s:>11.2f} {math.degrees(d.phi_switch_rad):>17.2f} {d.rate_switch_rad_s:>17.3f}")
    late = deadline + SUCCESS_TIME_TOL_S
    lowest = lowest_friction_on_time(mode, late, v_end, geometry.phi0_rad) - damper
    shortest_td = max(r["time_s"] for r in rows) - SUCCESS_TIME_TOL_S
    if lowest > 0 or math.isnan(lowest):
        print(f"lowest friction that can latch by t_d + {SUCCESS_TIME_TOL_S:g} s = {late:g} s: {lowest:.5g} N m s")
    else:
        print(f"every friction can latch by t_d + {SUCCESS_TIME_TOL_S:g} s = {late:g} s: the dampers brake enough")
        lowest = 0.0
    print(
        f"shortest t_d that every friction above can keep (last latch within t_d + {SUCCESS_TIME_TOL_S:g} s): "
        f"{shortest_td:.2f} s"
    )
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(
                {
                    "sections": params.sections,
                    "support": params.support,
                    "tension_max_n": params.tension_max_n,
                    "hinge_damper_nms": damper,
                    "phi0_rad": geometry.phi0_rad,
                    "v_end_rad_s": v_end,
                    "deploy_time_s": deadline,
                    "fastest": rows,
                    "lowest_friction_on_time_nms": lowest,
                    "shortest_deploy_time_s": shortest_td,
                },
                f,
                indent=1,
                default=float,
            )
        print(f"json: {args.json}")


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
