"""truss-eval: run an exported policy and report the deployment at each friction.

    truss-eval --policy RUNDIR/exported/policy.pt2 --friction-nms 0.0005,0.001,0.0015
               [--plots DIR] [--json FILE] [--mcap FILE [--mcap-envs 0,1]] [--device cpu]
    truss-eval --structure ring --sections 24 --policy P ...     (the full ring)
    truss-eval --structure ring --governor --ring-control FILE [--governor-told] ...
                                                  (the model-based ring controller: envs/controllers/governor.py)
    truss-eval --policy P|--baseline B --mismatch AXIS|RANGES.toml [--draws 1000] [--seed 0] [--json F]
                                                  (random model-to-real mismatches: train/robustness.py)
    truss-eval --structure ring --governor --ring-control FILE | --policy P --mismatch AXES [--draws 1000]
                                                  (the ring's real-world axes and faults: train/ring_robustness.py)

For each friction: latch time, latch velocity, peak torque and control energy (the work of the
three hinge torques). --plots writes what the paper plots: phi and phidot against time, the
torque against time, and, when the policy sits in a training run directory, the episode return
against training episodes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from train import robustness
from train.cli import (
    UsageError,
    check_device,
    check_distinct,
    check_flags_apply,
    check_output_dir,
    check_writable,
    claim_outputs,
    default_input,
    parse_env_ids,
    parse_float_list,
    run_main,
)
from train.structures import get_structure

RING_DRAWS_MAX = 100_000  # rings per axis of the ring's --mismatch


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="truss-eval", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--policy",
        default=None,
        help="exported policy: policy.pt2 (torch.export) or policy.pt (TorchScript), policy.json beside it",
    )
    p.add_argument("--structure", choices=("section", "ring"), default="section")
    p.add_argument(
        "--sections", default=None, help="ring: number of sections (default: the --ring-control file's, else 24)"
    )
    p.add_argument("--friction-nms", default="0.0005,0.001,0.0015", help="comma-separated frictions [N m s]")
    p.add_argument("--device", default="cpu")
    p.add_argument("--plots", default=None, help="write PNG plots into this directory")
    p.add_argument("--json", default=None, help="write the results as JSON")
    p.add_argument("--mcap", default=None, help="log the evaluated rollouts to this MCAP file")
    p.add_argument("--mcap-envs", default="0", help="indices of the evaluated envs (frictions) to log")
    p.add_argument("--ring-policy", default=None, help="ring: a ring-trained policy to compare")
    p.add_argument(
        "--governor",
        action="store_true",
        help="ring: evaluate the model-based controller (envs/controllers/governor.py) instead of a policy",
    )
    p.add_argument("--ring-control", default=None, help="ring, --governor: the design (a ring-control file)")
    p.add_argument(
        "--deploy-time-s",
        default=None,
        help="--governor: the deadline t_d [s] it deploys for and is judged by (default the section file's 10 s; "
        "the episode lasts at least t_d + 5 s)",
    )
    p.add_argument(
        "--governor-told",
        action="store_true",
        help="--governor: tell it each ring's friction (default: it estimates the friction)",
    )
    p.add_argument(
        "--rings-per-friction",
        type=int,
        default=1,
        help="ring: rings per friction in an ensemble of randomized rings (default 1)",
    )
    p.add_argument(
        "--hinge-scatter",
        type=float,
        default=0.0,
        help="ring: each hinge's friction times a factor uniform in 1 +- S (default 0)",
    )
    p.add_argument(
        "--capstan-mu-scale",
        default="1,1",
        metavar="LOW,HIGH",
        help="ring: each ring's real mu_p, uniform in [LOW, HIGH] times the design's (default 1,1)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the random rings (ring ensemble) or of the mismatch draws (default 0)",
    )
    robustness.add_arguments(p)
    return p


DEFAULT_SECTIONS = 24  # assets/ring.toml's ring


def design_sections(ring_control) -> int | None:
    """The sections a ring-control file's [design] sets (its base's included), if it is readable
    and sets a whole number; else None (loading the file later names what is wrong with it)."""
    from kernels.configfile import ConfigError, read_toml_with_base

    if not ring_control or not Path(ring_control).is_file():
        return None
    try:
        sections = read_toml_with_base(Path(ring_control)).get("design", {}).get("sections")
    except (ConfigError, AttributeError):
        return None
    return sections if isinstance(sections, int) and not isinstance(sections, bool) else None


# The flags each kind of evaluation reads, beyond --policy, --structure, --device and --json. A flag
# set away from its default where it is not read is refused in one line: it would change nothing.
_READS = {
    "section": {"friction_nms", "plots", "mcap", "mcap_envs"},
    "ring": {
        "sections",
        "friction_nms",
        "plots",
        "mcap",
        "mcap_envs",
        "ring_policy",
        "governor",
        "ring_control",
        "deploy_time_s",
        "governor_told",
        "rings_per_friction",
        "hinge_scatter",
        "capstan_mu_scale",
        "seed",
    },
    "mismatch": {"mismatch", "draws", "failing", "baseline", "tracking_gains", "open_loop_csv", "seed"},
    "ring-mismatch": {
        "sections",
        "friction_nms",
        "mismatch",
        "draws",
        "seed",
        "governor",
        "ring_control",
        "hinge_scatter",
        "capstan_mu_scale",
    },
}
_MODE_NAMES = {
    "section": "--structure section",
    "ring": "--structure ring",
    "mismatch": "--mismatch or --baseline",
    "ring-mismatch": "--structure ring --mismatch",
}


def inputs_of(args) -> dict:
    """{label: path} of every file the evaluation reads: the policies and their policy.json, the
    ring-control file, the open-loop schedule, the mismatch ranges, the section and ring files."""
    from kernels.configfile import ASSETS_DIR, RING_FILE
    from kernels.geometry import SECTION_FILE

    inputs = {"--policy": args.policy, "--ring-policy": args.ring_policy, "--ring-control": args.ring_control}
    for flag in ("--policy", "--ring-policy"):
        if inputs[flag]:
            inputs[f"{flag}'s policy.json"] = Path(inputs[flag]).with_name("policy.json")
    if args.baseline == "open-loop" or args.open_loop_csv:
        inputs.update(
            default_input("--open-loop-csv", args.open_loop_csv, ASSETS_DIR / "baselines" / "open_loop_nominal.csv")
        )
    for name in str(args.mismatch or "").split(","):
        if name.strip().endswith(".toml"):
            inputs[f"--mismatch {name.strip()}"] = name.strip()
    inputs["the section file"] = SECTION_FILE
    if args.structure == "ring":
        inputs["the ring file"] = RING_FILE
    return inputs


def outputs_of(args) -> dict:
    return {"--json": args.json, "--mcap": args.mcap}


def check_outputs(args) -> None:
    """--json, --mcap and --plots, checked before any work (nothing is created): writable, and
    none of them an input or another output."""
    if args.json:
        check_writable(args.json, "--json")
    if args.mcap:
        check_writable(args.mcap, "--mcap")
    if args.plots:
        check_output_dir(args.plots, "--plots")
    check_distinct({**outputs_of(args), "--plots": args.plots}, inputs_of(args))


SEED_MAX = 2**63 - 1  # torch's and numpy's generators take it; the ring ensemble's and the draws' seed


def _body(argv):
    parser = _parser()
    args = parser.parse_args(argv)
    ring_mismatch = args.structure == "ring" and args.mismatch is not None
    mode = "ring-mismatch" if ring_mismatch else "mismatch" if robustness.wanted(args) else args.structure
    check_flags_apply(parser, args, _READS, mode, _MODE_NAMES)
    if not 0 <= args.seed <= SEED_MAX:
        raise UsageError(f"--seed must lie in [0, 2^63), got {args.seed}")
    if robustness.wanted(args) and not ring_mismatch:
        check_outputs(args)
        with claim_outputs(outputs_of(args), "truss-eval"):
            return robustness.main_robustness(args)
    if ring_mismatch and not 1 <= args.draws <= RING_DRAWS_MAX:
        raise UsageError(f"--draws must lie in [1, {RING_DRAWS_MAX}] for the ring, got {args.draws}")
    if args.governor:  # with --structure ring only (check_flags_apply)
        if args.policy or args.ring_policy:
            raise UsageError("--governor replaces --policy and --ring-policy: give one or the other")
        if not args.ring_control:
            raise UsageError("--governor needs --ring-control FILE (the design it drives)")
    elif args.policy is None:
        raise UsageError("--policy is required")
    elif args.ring_control or args.governor_told or args.deploy_time_s is not None:
        raise UsageError("--ring-control, --governor-told and --deploy-time-s go with --governor")
    if args.sections is None:
        args.sections = design_sections(args.ring_control) or DEFAULT_SECTIONS
    if not str(args.sections).strip().isdigit() or not str(args.sections).isascii():
        raise UsageError(f"--sections must be a whole number, got {args.sections!r}")
    args.sections = int(args.sections)
    frictions = parse_float_list(args.friction_nms, "--friction-nms")
    if min(frictions) < 0:
        raise UsageError(f"--friction-nms must be >= 0, got {min(frictions)!r}")
    structure = get_structure(args.structure)
    structure.check_eval_args(args, frictions)  # the structure's own flags, before torch and Warp load
    from kernels.geometry import load_section
    from train.ppo.memory import check_evaluation_memory

    rings = (
        args.draws if ring_mismatch else len(frictions) * (args.rings_per_friction if args.structure == "ring" else 1)
    )
    sections = args.sections if args.structure == "ring" else 1
    what = f"--friction-nms: {len(frictions)} friction(s)" + (
        f" x --rings-per-friction {args.rings_per_friction} rings of {sections} sections"
        if args.structure == "ring"
        else ""
    )
    if ring_mismatch:
        what = f"--draws {args.draws} rings of {sections} sections"
    check_evaluation_memory(rings, load_section().episode_steps, sections, what)
    check_outputs(args)
    mcap_envs = [0]
    if args.mcap:
        mcap_envs = parse_env_ids(
            args.mcap_envs,
            len(frictions),
            "--mcap-envs",
            what=f"{len(frictions)} env(s), one per friction, indices 0..{len(frictions) - 1}",
        )
    for flag in ("policy", "ring_policy", "ring_control"):
        path = getattr(args, flag)
        if path is not None and not Path(path).is_file():
            raise UsageError(f"--{flag.replace('_', '-')} file not found: {path}")
    check_device(args.device)  # the last check: it loads Warp and, for cuda, torch
    with claim_outputs(outputs_of(args), "truss-eval"):
        if ring_mismatch:
            from train import ring_robustness

            return ring_robustness.main(args, frictions)
        structure.evaluate_command(args, frictions, mcap_envs)


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
