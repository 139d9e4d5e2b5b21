"""truss-rollout: an open-loop deployment of one section (or the ring) from a torque table.

    truss-rollout --torque-csv IN.csv --friction-nms C --out OUT.csv [--phi0-deg D] [--device cpu]

IN.csv has the columns t_s,torque_nm: the torque at each V hinge, held from each row's time to
the next row's; the first row is at t = 0 and the last row's time ends the rollout. A control
step takes the torque in force at its start. OUT.csv has t_s,phi_rad,phidot_rad_s,latched, one
row per control step (0.05 s) from t = 0 to the last input time.

The ring: --structure ring [--ring-file DESIGN.toml] (train/structures/ring.py has its table and
CSV: one tension for every motor, or a column per motor).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from kernels.configfile import RING_FILE
from kernels.geometry import SECTION_FILE
from train.cli import (
    UsageError,
    check_device,
    check_distinct,
    check_flags_apply,
    check_writable,
    claim_outputs,
    default_input,
    parse_env_ids,
    parse_float,
    run_main,
)
from train.schedule import MAX_SECTIONS
from train.structures import get_structure


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="truss-rollout", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--structure", choices=("section", "ring"), default="section")
    p.add_argument("--torque-csv", help="section: t_s,torque_nm table (torque at each V hinge)")
    p.add_argument("--tension-csv", help="ring: t_s,tension_n table (motor tension)")
    p.add_argument(
        "--friction-nms", default=None, help="viscous friction at each V hinge [N m s] (section default 0.001)"
    )
    p.add_argument("--phi0-deg", default=None, help="initial fold angle [deg], in (0, 180)")
    p.add_argument("--sections", default=None, help="ring: number of sections (>= 3)")
    p.add_argument(
        "--ring-file", default=None, help="ring: the ring and its actuation design (default assets/ring.toml)"
    )
    p.add_argument("--out", required=True, help="output CSV")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda[:N]")
    p.add_argument("--mcap", default=None, help="also log the rollout to this MCAP file")
    p.add_argument("--mcap-envs", default="0", help="env indices to log (a rollout has env 0 only)")
    return p


# The flags each structure's rollout reads of those that are not shared; any other is refused.
_READS = {"section": {"torque_csv"}, "ring": {"tension_csv", "sections", "ring_file"}}
_MODE_NAMES = {s: f"--structure {s}" for s in _READS}


def check_args(args) -> None:
    """Every check that needs no simulation, before any output exists; numbers parsed in place.
    The device last: probing it loads Warp (a bad flag is refused without it)."""
    check_writable(args.out, "--out")
    if args.mcap:
        check_writable(args.mcap, "--mcap")
        parse_env_ids(args.mcap_envs, 1, what="a rollout has env 0 only")
    table = ("--tension-csv", args.tension_csv) if args.structure == "ring" else ("--torque-csv", args.torque_csv)
    if args.ring_file is not None:
        if not Path(args.ring_file).is_file():
            raise UsageError(f"--ring-file not found: {args.ring_file}")
    inputs = {table[0]: table[1], "the section file": SECTION_FILE}
    if args.structure == "ring":
        inputs.update(default_input("--ring-file", args.ring_file, RING_FILE))
    check_distinct({"--out": args.out, "--mcap": args.mcap}, inputs)
    if args.friction_nms is not None:
        args.friction_nms = parse_float(args.friction_nms, "--friction-nms")
        if not (math.isfinite(args.friction_nms) and args.friction_nms >= 0):
            raise UsageError(f"--friction-nms must be finite and >= 0, got {args.friction_nms!r}")
        if args.structure == "section":  # the ring's bound takes its ring file's substeps and damper
            from kernels.bounds import check_friction
            from kernels.geometry import load_section

            try:
                check_friction(args.friction_nms, load_section(), "--friction-nms")
            except ValueError as err:
                raise UsageError(str(err)) from None
    if args.phi0_deg is not None:
        args.phi0_deg = parse_float(args.phi0_deg, "--phi0-deg")
        if not (math.isfinite(args.phi0_deg) and 0.0 < args.phi0_deg < 180.0):
            raise UsageError(f"--phi0-deg must lie in (0, 180), got {args.phi0_deg!r}")
    if args.sections is not None:
        text = str(args.sections).strip()
        if not text.lstrip("+-").isdigit() or not text.isascii():
            raise UsageError(f"--sections must be a whole number, got {args.sections!r}")
        args.sections = int(text)
        if not 3 <= args.sections <= MAX_SECTIONS:
            raise UsageError(f"--sections must lie in [3, {MAX_SECTIONS}], got {args.sections}")
    check_device(args.device, need_torch=False)


def _body(argv):
    parser = _parser()
    args = parser.parse_args(argv)
    check_flags_apply(parser, args, _READS, args.structure, _MODE_NAMES)
    check_args(args)
    with claim_outputs({"--out": args.out, "--mcap": args.mcap}, "truss-rollout"):
        get_structure(args.structure).rollout_command(args, Path(args.out))


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
