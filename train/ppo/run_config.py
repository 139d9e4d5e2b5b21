"""truss-train's settings: the command line, the checks of a new or resumed run, the run record
(run.json) and the rsl-rl configuration built from the case and assets/train.toml."""

from __future__ import annotations

import argparse
import json
import math
import os
import tomllib
from pathlib import Path

from train.cli import UsageError, check_device, check_device_name, parse_float_list
from train.ppo.checkpoints import load_checkpoint
from train.ppo.memory import check_memory
from train.ppo.rundir import RunDir

DESCRIPTION = """truss-train: train the paper's actor-critic with rsl-rl's PPO on the batched section simulator.

    truss-train --case 3 --num-envs 1024 [--device cuda] [--iterations 600] [--seed 0] [--out RUNDIR]
                [--paper-form] [--friction-curriculum LOW,HIGH[,ITERS]] [--init-from CKPT]
                [--friction-nms C] [--control-weight R] [--until-success] [--resume RUNDIR]
    truss-train --structure ring --sections 24 --case 3 --num-envs 512 --init-from RUNDIR/model_best.pt ...
                                                                    (the full ring: train/structures/ring.py)

RUNDIR gets TensorBoard logs, `checkpoint_latest.pt` (every --checkpoint-interval iterations and
on SIGINT/SIGTERM), `model_best.pt` (the best policy by a deterministic evaluation after each
iteration), `run.json` (the command's settings), `summary.json`, and `exported/policy.pt2`
(torch.export), `exported/policy.pt` (TorchScript), `exported/policy.onnx` and `exported/policy.json` for the
best policy.

One run owns its directory: without --out each run gets a new one (runs/caseN-<time>, -2, -3 ...
for runs started in the same second), and a run holds a lock on it (.truss-train.lock) for its
life, so a second truss-train given the same --out or --resume refuses. A run that fails or is
stopped before its first checkpoint removes the directory it created: there is nothing to resume.
--resume RUNDIR continues with the run's own settings (run.json); it takes --iterations (a new
total, to extend the run) and --quiet, and refuses any other flag.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="truss-train", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--case", type=int, help="training case of Table 4 (1-9; 4 and 5 train as case 3)")
    p.add_argument("--case-file", default=None, help="a case TOML of one's own (in the format of assets/cases)")
    p.add_argument("--paper-form", action="store_true", help="train the case exactly as printed (no variant)")
    p.add_argument("--num-envs", type=int, help="parallel environments; under torchrun, per process (per GPU)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--iterations", type=int, default=600, help="PPO iterations (default 600)")
    p.add_argument(
        "--steps-per-env", type=int, default=None, help="rollout length per iteration (default: assets/train.toml)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (default runs/caseN-<time>)")
    p.add_argument(
        "--friction-curriculum",
        default=None,
        metavar="LOW,HIGH[,ITERS]",
        help="draw per-env friction [N m s] from a range widening to [LOW, HIGH] over ITERS iterations",
    )
    p.add_argument("--friction-nms", type=float, default=None, help="train at this friction instead of the case's")
    p.add_argument("--control-weight", type=float, default=None, help="set the control weights R1 = R2 (cost 2, 3)")
    p.add_argument("--init-from", default=None, help="start from this checkpoint's actor and critic (fine-tuning)")
    p.add_argument(
        "--until-success", action="store_true", help="stop at the first policy that meets the success criterion"
    )
    p.add_argument(
        "--time-limit-s",
        type=float,
        default=None,
        help="stop after the iteration that passes this wall-clock time from the start, then export as usual",
    )
    p.add_argument(
        "--checkpoint-interval",
        type=int,
        default=None,
        help="iterations between checkpoint_latest.pt writes (default: assets/train.toml runner.save_interval)",
    )
    p.add_argument(
        "--resume",
        default=None,
        metavar="RUNDIR",
        help="continue an interrupted run from its checkpoint (takes --iterations and --quiet only)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a setting of assets/train.toml (TOML value), e.g. --set ppo.entropy_coef=0",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line per iteration")
    p.add_argument(
        "--structure", default="section", help="section (default) or ring: the full ring (train/structures/ring.py)"
    )
    p.add_argument("--sections", type=int, default=None, help="ring: number of sections (default: assets/ring.toml)")
    p.add_argument("--motor-layout", default=None, help="ring: one or two motors (default: assets/ring.toml)")
    p.add_argument(
        "--ring-control",
        default=None,
        metavar="FILE",
        help="ring: train a whole-ring controller from scratch for the design and rings of FILE "
        "(assets/ring-control/*.toml)",
    )
    return p


SEED_MAX = 2**32 - 1  # numpy's and most tools' seeds; torch takes 64 bits but seeds seed + rank


def validate_args(args, sections: int = 1):
    """Every flag of a new run checked before any work: one-line errors naming the flag and the
    value. Returns the case and the training settings (sections: of each ring env, for memory)."""
    from envs.limits import CASE_NUMBERS

    if args.case is not None and args.case_file is not None:
        raise UsageError(
            f"give --case or --case-file, not both (got --case {args.case} and --case-file {args.case_file})"
        )
    if args.case_file is None:
        if args.case is None:
            raise UsageError("--case is required (1-9)")
        if args.case not in CASE_NUMBERS:
            raise UsageError(f"unknown case {args.case} (known: 1-9)")
    check_run_numbers(args)  # the flags alone, before torch and Warp load
    overrides = parse_overrides(args.set)
    if args.case_file is not None and not Path(args.case_file).is_file():
        raise UsageError(f"--case-file not found: {args.case_file}")
    if args.init_from is not None and not Path(args.init_from).is_file():
        raise UsageError(f"--init-from checkpoint not found: {args.init_from}")
    check_out(args)
    # deferred: envs.cases loads torch and Warp, and a bad flag is refused without them
    from envs.cases import load_case, load_case_file, load_train_settings

    if args.case_file is not None:
        case = load_case_file(args.case_file, paper_form=args.paper_form)  # any bad key or value fails here
        args.case = case.number
    else:
        case = load_case(args.case, paper_form=args.paper_form)
    settings = load_train_settings(overrides=overrides, case=case)  # unknown keys, bad values fail here
    check_run_values(args, case, settings, sections)
    return case, settings


def check_out(args) -> None:
    """--out: a directory that is new, or empty, and not in use by another run."""
    if args.out is not None and int(os.environ.get("RANK", "0")) == 0:  # rank 0 alone writes there
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out is not a directory: {args.out}")
        holder = RunDir.holder(out)
        if holder is not None:
            raise UsageError(f"--out {args.out}: the run directory is in use by another truss-train (process {holder})")
        if out.is_dir() and any(p.name != RunDir.LOCK for p in out.iterdir()):
            raise UsageError(f"--out directory is not empty: {args.out} (use --resume to continue a run)")


def check_run_numbers(args) -> None:
    """The run's numbers on their own (no case, no settings), against the bounds where the model
    holds and training stays finite (envs/limits.py, torch-free): what a bad flag is refused by
    before torch and Warp load. The device's name too (whether the machine has it: check_run_values)."""
    from envs.limits import ITERATIONS_MAX, STEPS_PER_ENV_MAX, WEIGHT_MAX, friction_limit_nms

    if args.num_envs is None or args.num_envs < 1:
        raise UsageError(f"--num-envs must be >= 1, got {args.num_envs}")
    if not 1 <= args.iterations <= ITERATIONS_MAX:
        raise UsageError(f"--iterations must lie in [1, {ITERATIONS_MAX}], got {args.iterations}")
    if args.steps_per_env is not None and not 1 <= args.steps_per_env <= STEPS_PER_ENV_MAX:
        raise UsageError(f"--steps-per-env must lie in [1, {STEPS_PER_ENV_MAX}], got {args.steps_per_env}")
    if args.checkpoint_interval is not None and args.checkpoint_interval < 1:
        raise UsageError(f"--checkpoint-interval must be >= 1, got {args.checkpoint_interval}")
    if not 0 <= args.seed <= SEED_MAX:
        raise UsageError(f"--seed must lie in [0, {SEED_MAX}], got {args.seed}")
    limit = friction_limit_nms()  # where one RK4 substep of the hinge is stable (kernels/section.py)
    for flag, high, unit in (("friction_nms", limit, " N m s"), ("control_weight", WEIGHT_MAX, "")):
        v = getattr(args, flag)
        if v is not None and not (math.isfinite(v) and 0 <= v <= high):
            raise UsageError(f"--{flag.replace('_', '-')} must be finite and in [0, {high:.4g}]{unit}, got {v!r}")
    if args.friction_curriculum is not None:
        values = parse_float_list(args.friction_curriculum, "--friction-curriculum")
        if len(values) not in (2, 3) or not 0 <= values[0] <= values[1] <= limit:
            raise UsageError(
                f"--friction-curriculum must be LOW,HIGH[,ITERS] with 0 <= LOW <= HIGH <= "
                f"{limit:.4g} N m s, got {args.friction_curriculum!r}"
            )
        if len(values) == 3 and not (1 <= values[2] <= ITERATIONS_MAX and values[2] == int(values[2])):
            raise UsageError(
                f"--friction-curriculum ITERS must be an integer in [1, {ITERATIONS_MAX}], got {values[2]!r}"
            )
    check_device_name(args.device)


def check_run_values(args, case, settings: dict, sections: int = 1) -> None:
    """The numbers of a run (new or resumed), against the bounds where the model holds and
    training stays finite, with the case's and the settings', and what the run's memory will need."""
    check_run_numbers(args)
    if case.mismatch.per_hinge:  # the frictions trained on, each times the case's largest hinge factor
        import dataclasses

        from envs.mismatch import check_friction_draws
        from kernels.configfile import ConfigError

        given = [v for v in (args.friction_nms,) if v is not None]
        if args.friction_curriculum is not None:
            given.append(parse_float_list(args.friction_curriculum, "--friction-curriculum")[1])
        try:
            check_friction_draws(
                dataclasses.replace(case.mismatch, friction_nms=None),
                given,
                f"--friction-nms or --friction-curriculum's HIGH with {case.source}'s [mismatch]",
            )
        except ConfigError as err:
            raise UsageError(str(err)) from None
    check_device(args.device)
    steps = args.steps_per_env or settings["runner"]["num_steps_per_env"]
    batches = settings["ppo"]["num_mini_batches"]
    if batches > args.num_envs * steps:
        raise UsageError(
            f"ppo.num_mini_batches = {batches} is more than the {args.num_envs * steps} samples of "
            f"an iteration (--num-envs {args.num_envs} x {steps} steps per env)"
        )
    check_memory(args.num_envs, steps, sections, args.device, int(os.environ.get("WORLD_SIZE", "1")))


def parse_overrides(items: list[str]) -> dict:
    """--set ppo.entropy_coef=0 -> {"ppo": {"entropy_coef": 0}} (values parsed as TOML)."""
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise UsageError(f"--set expects SECTION.KEY=VALUE, got {item!r}")
        try:
            parsed = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value.strip()  # a bare word: a string
        out.setdefault(section, {})[name] = parsed
    return out


def rsl_rl_config(case, settings: dict, steps_per_env: int | None) -> dict:
    runner, ppo = settings["runner"], settings["ppo"]
    actor = {
        "class_name": "envs.actor:PaperActor",
        "activation": runner["activation"],
        **{k: v for k, v in case.actor.items() if v is not None},
    }
    return {
        "num_steps_per_env": steps_per_env or runner["num_steps_per_env"],
        "save_interval": 10**9,  # checkpoints are written by the hooks
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {"class_name": "PPO", **ppo},
        "actor": actor,
        "critic": {
            "class_name": "MLPModel",
            "hidden_dims": runner["critic_hidden_dims"],
            "activation": runner["activation"],
            "obs_normalization": True,
        },
        "logger": "tensorboard",
    }


RESUME_FLAGS = ("resume", "iterations", "quiet")


LATER_FLAGS = ("time_limit_s", "ring_control")  # flags a run.json of an earlier version lacks


RUN_KEYS = ("args", "case", "paper_form", "variant_note", "settings")


def given_flags(argv) -> set[str]:
    """The flags the command line names (argparse fills in defaults for the rest)."""
    p = build_parser()
    for action in p._actions:
        action.default = argparse.SUPPRESS
    return set(vars(p.parse_args(argv)))


def read_run_record(rundir) -> dict:
    """RUNDIR/run.json, checked: valid JSON, every key a run record has, values of the flags' types."""
    rundir = Path(rundir)
    path = rundir / "run.json"
    if not rundir.is_dir():
        raise UsageError(f"--resume: no run directory {rundir}")
    if not path.is_file():
        raise UsageError(f"--resume: no run.json in {rundir} (not a truss-train run directory)")
    try:
        record = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise UsageError(f"--resume: {path} is not UTF-8 text") from None
    except json.JSONDecodeError as err:
        raise UsageError(f"--resume: {path} is not valid JSON ({err})") from None
    if not isinstance(record, dict):
        raise UsageError(f"--resume: {path} must hold a JSON object, got {type(record).__name__}")
    for key in RUN_KEYS:
        if key not in record:
            raise UsageError(f"--resume: {path} has no key {key!r} (not a complete truss-train run record)")
    if not isinstance(record["args"], dict):
        raise UsageError(f"--resume: {path}: args must be an object")
    for action in build_parser()._actions:
        if action.dest == "help":
            continue
        if action.dest not in record["args"]:
            if action.dest in LATER_FLAGS:  # a run recorded before the flag existed did not give it
                record["args"][action.dest] = action.default
                continue
            raise UsageError(f"--resume: {path} has no key 'args.{action.dest}'")
        value = record["args"][action.dest]
        kind = bool if action.const is True else list if action.dest == "set" else action.type or str
        if not ((value is None and action.default is None) or _is_kind(value, kind)):
            raise UsageError(f"--resume: {path}: args.{action.dest} must be {kind.__name__}, got {value!r}")
    return record


def _is_kind(value, kind) -> bool:
    if kind is bool or isinstance(value, bool):
        return kind is bool and isinstance(value, bool)
    if kind is float:
        return isinstance(value, (int, float))
    if kind is list:
        return isinstance(value, list) and all(isinstance(v, str) for v in value)
    return isinstance(value, kind)


def resumed_ring(record: dict, resumed, where: Path) -> None:
    """A ring run continues with the ring and the ring-control file its run.json recorded
    ("ring": the design it trained, "ring_control": the file's tables), not with what
    assets/ring.toml or the file at --ring-control's path hold now: record["_ring_params"] and
    record["_ring_control"], checked (UsageError naming run.json). A run recorded without them
    (an earlier version) reads the files as a new run does."""
    from kernels.configfile import ConfigError

    ring = record.get("ring")
    if isinstance(ring, dict):
        from kernels.geometry import load_section
        from kernels.ring import RingParams, check_design

        try:
            params = RingParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in ring.items()})
            check_design(params, load_section(), f"{where} [ring]")
        except (ConfigError, TypeError, ValueError) as err:
            raise UsageError(f"--resume: {where}: ring: {err}" if str(where) not in str(err) else str(err)) from None
        record["_ring_params"] = params
    if resumed.ring_control and "ring_control" in record:
        import sys

        from envs.ring_control import load_ring_control, ring_control_from_record

        try:
            control = ring_control_from_record(record["ring_control"], f"{where} [ring_control]", resumed.ring_control)
        except ConfigError as err:
            raise UsageError(f"--resume: {err}") from None
        record["_ring_control"] = control
        try:  # the file as it is now: an edit since the run started is not taken, and is told
            changed = load_ring_control(resumed.ring_control).raw != control.raw
        except ConfigError:
            changed = True
        if changed:
            print(
                f"note: {resumed.ring_control} differs from the run's (or is gone); the run continues with the "
                f"ring-control file its run.json recorded",
                file=sys.stderr,
            )


def resumed_run(args, given, rundir: Path, record: dict):
    """The resumed run's arguments, case, settings and checkpoint, every part checked."""
    from envs.cases import case_from_table, case_path, check_train_settings

    resumed = argparse.Namespace(**record["args"])
    resumed.resume, resumed.out = None, str(rundir)
    where = rundir / "run.json"
    source = resumed.case_file or (str(case_path(resumed.case)) if resumed.case in range(1, 10) else str(where))
    record["_case"] = case_from_table(
        record["case"],
        f"{where} [case]",
        bool(record["paper_form"]),
        record["variant_note"] if isinstance(record["variant_note"], str) else None,
    )
    record["_case"].source = source
    record["_settings"] = check_train_settings(record["settings"], f"{where} [settings]")
    ring = record.get("ring")
    sections = ring.get("sections", 1) if isinstance(ring, dict) else 1
    if isinstance(sections, bool) or not isinstance(sections, int) or sections < 1:
        raise UsageError(f"--resume: {where}: ring.sections must be an integer >= 1, got {sections!r}")
    if resumed.structure == "ring":
        resumed_ring(record, resumed, where)
    history = rundir / "history.csv"  # rewritten up to the checkpoint's iteration (Trainer.restore)
    if history.is_file():
        try:
            history.read_bytes().decode("utf-8")
        except UnicodeDecodeError as err:
            raise UsageError(
                f"--resume: {history} is not UTF-8 text (byte {err.start}): not a truss-train log"
            ) from None
    ckpt_path = rundir / "checkpoint_latest.pt"
    if not ckpt_path.is_file():
        raise UsageError(f"--resume: no checkpoint_latest.pt in {rundir}")
    checkpoint = load_checkpoint(ckpt_path, "--resume")
    done = checkpoint.get("iter")
    if isinstance(done, bool) or not isinstance(done, int) or done < 0 or not isinstance(checkpoint.get("infos"), dict):
        raise UsageError(
            f"--resume: {ckpt_path} has no iteration count and run state; expected a "
            f"checkpoint_latest.pt of truss-train"
        )
    if "iterations" in given:
        if args.iterations < done:
            raise UsageError(
                f"--iterations {args.iterations}: the run has done {done} iterations already "
                f"(give a larger total to extend it)"
            )
        resumed.iterations = args.iterations
    if "quiet" in given:
        resumed.quiet = True
    check_run_values(resumed, record["_case"], record["_settings"], sections)
    return resumed, checkpoint
