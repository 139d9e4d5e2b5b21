"""truss-train: train the paper's actor-critic with rsl-rl's PPO on the batched section simulator.

    truss-train --case 3 --num-envs 1024 [--device cuda] [--iterations 600] [--seed 0] [--out RUNDIR]
                [--paper-form] [--friction-curriculum LOW,HIGH[,ITERS]] [--init-from CKPT]
                [--friction-nms C] [--control-weight R] [--until-success] [--resume RUNDIR]
    truss-train --structure ring --sections 24 --case 3 --num-envs 512 --init-from RUNDIR/model_best.pt ...
                                                                    (the full ring: train/train_ring.py)

RUNDIR gets TensorBoard logs, `checkpoint_latest.pt` (every --checkpoint-interval iterations and
on SIGINT/SIGTERM), `model_best.pt` (the best policy by a deterministic evaluation after each
iteration), `run.json` (the command's settings), `summary.json`, and `exported/policy.pt`
(TorchScript), `exported/policy.onnx` and `exported/policy.json` for the best policy.

One run owns its directory: without --out each run gets a new one (runs/caseN-<time>, -2, -3 ...
for runs started in the same second), and a run holds a lock on it (.truss-train.lock) for its
life, so a second truss-train given the same --out or --resume refuses. A run that fails or is
stopped before its first checkpoint removes the directory it created: there is nothing to resume.
--resume RUNDIR continues with the run's own settings (run.json); it takes --iterations (a new
total, to extend the run) and --quiet, and refuses any other flag.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import datetime
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
import warnings
from pathlib import Path

from train.cli import UsageError, atomic_write, check_device, init_warp, parse_float_list, run_main

T_START = time.time()


# --- settings --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="truss-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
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
    p.add_argument("--structure", default="section", help="section (default) or ring: the full ring (train.train_ring)")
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
MEMORY_SHARE = 0.9  # of the memory available now that the envs and a rollout may take
# Bytes per env, estimated from the peak RSS of short CPU runs (docs/training-memory.md): a fixed
# part (state arrays, torch views, the env's buffers) and, per rollout step, the PPO storage and
# update, which grows with the ring's sections (a section env counts as one).
BYTES_PER_ENV = 4096
BYTES_PER_ENV_STEP = 300
BYTES_PER_SECTION_STEP = 70


def validate_args(args, sections: int = 1):
    """Every flag of a new run checked before any work: one-line errors naming the flag and the
    value. Returns the case and the training settings (sections: of each ring env, for memory)."""
    from envs.cases import CASE_NUMBERS, load_case, load_case_file, load_train_settings

    if args.case is not None and args.case_file is not None:
        raise UsageError(
            f"give --case or --case-file, not both (got --case {args.case} and --case-file {args.case_file})"
        )
    if args.case_file is not None:
        case = load_case_file(args.case_file, paper_form=args.paper_form)  # any bad key or value fails here
        args.case = case.number
    else:
        if args.case is None:
            raise UsageError("--case is required (1-9)")
        if args.case not in CASE_NUMBERS:
            raise UsageError(f"unknown case {args.case} (known: 1-9)")
        case = load_case(args.case, paper_form=args.paper_form)
    settings = load_train_settings(overrides=parse_overrides(args.set), case=case)  # unknown keys, bad values fail here
    check_run_values(args, case, settings, sections)
    if args.init_from is not None and not Path(args.init_from).is_file():
        raise UsageError(f"--init-from checkpoint not found: {args.init_from}")
    if args.out is not None and int(os.environ.get("RANK", "0")) == 0:  # rank 0 alone writes there
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out is not a directory: {args.out}")
        holder = RunDir.holder(out)
        if holder is not None:
            raise UsageError(f"--out {args.out}: the run directory is in use by another truss-train (process {holder})")
        if out.is_dir() and any(p.name != RunDir.LOCK for p in out.iterdir()):
            raise UsageError(f"--out directory is not empty: {args.out} (use --resume to continue a run)")
    return case, settings


def check_run_values(args, case, settings: dict, sections: int = 1) -> None:
    """The numbers of a run (new or resumed), against the bounds where the model holds and
    training stays finite, and what the run's memory will need."""
    from envs.cases import ITERATIONS_MAX, STEPS_PER_ENV_MAX, WEIGHT_MAX, friction_limit_nms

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
    check_device(args.device)
    steps = args.steps_per_env or settings["runner"]["num_steps_per_env"]
    batches = settings["ppo"]["num_mini_batches"]
    if batches > args.num_envs * steps:
        raise UsageError(
            f"ppo.num_mini_batches = {batches} is more than the {args.num_envs * steps} samples of "
            f"an iteration (--num-envs {args.num_envs} x {steps} steps per env)"
        )
    check_memory(args.num_envs, steps, sections, args.device, int(os.environ.get("WORLD_SIZE", "1")))


def available_memory_bytes(device: str) -> int | None:
    """Free memory on the device the envs live on: the GPU's, or MemAvailable of /proc/meminfo."""
    if device.startswith("cuda"):
        import torch

        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None  # not Linux: no check


def check_memory(num_envs: int, steps: int, sections: int, device: str, processes: int = 1) -> None:
    """Refuse, before allocating, a run whose envs and rollout cannot fit in memory."""
    need = num_envs * (BYTES_PER_ENV + steps * (BYTES_PER_ENV_STEP + BYTES_PER_SECTION_STEP * sections))
    if device == "cpu":
        need *= processes  # torchrun's CPU processes share the machine's memory
    free = available_memory_bytes(device)
    if free is not None and need > MEMORY_SHARE * free:
        what = f"{num_envs} rings of {sections} sections" if sections > 1 else f"{num_envs} envs"
        raise UsageError(
            f"--num-envs {num_envs}: {what} with {steps} steps per iteration need about "
            f"{need / 1e9:.3g} GB, more than the {free / 1e9:.3g} GB available on {device}"
        )


def parse_overrides(items: list[str]) -> dict:
    """--set ppo.entropy_coef=0 -> {"ppo": {"entropy_coef": 0}} (values parsed as TOML)."""
    import tomllib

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


# --- the per-iteration work ------------------------------------------------------------------
class TrainingHooks:
    """Curriculum, deterministic evaluation and best policy, checkpoints and progress."""

    def __init__(self, trainer):
        self.t = trainer

    def before_iteration(self, it: int) -> None:
        t = self.t
        if t.world > 1 and it == t.start_iteration:  # after rank 0's parameters were broadcast
            print(f"rank {t.rank}/{t.world}: parameters {t.runner.parameter_digest()} at the start", flush=True)
        if t.curriculum is not None:
            low, high, iters = t.curriculum
            w = min(1.0, (it + 1) / iters)
            center = min(max(t.train_friction, low), high)
            t.env.set_friction_range(center - w * (center - low), center + w * (high - center))

    def checkpoint(self) -> None:
        if self.t.is_main:
            self.t.save_latest()

    def after_iteration(self, it: int, total_it: int, iteration_time: float, episode_logs: list) -> bool:
        t = self.t
        t.env_steps += t.cfg["num_steps_per_env"] * t.env.num_envs * t.world
        t.run_time += iteration_time
        if not t.is_main:  # only rank 0 evaluates, writes and prints; it decides when to stop
            return t.agree_on_stop(False)
        stop = False
        evaluated = None
        if (it + 1) % t.settings["runner"]["eval_interval"] == 0 or it + 1 == total_it:
            evaluated = t.evaluate_current()
            score = evaluated["score"]
            if score < t.best["score"]:
                t.best = {"score": score, "iteration": it + 1, "deployments": evaluated["deployments"]}
                t.runner.save(str(t.rundir / "model_best.pt"), infos=t.infos())
            mark = {
                "iteration": it + 1,
                "wall_clock_s": time.time() - T_START,
                "train_time_s": t.run_time,
                "env_steps": t.env_steps,
                "episodes": t.env_steps / t.env.max_episode_length,
                "deployments": evaluated["deployments"],
            }
            if evaluated["deadline_met"] and t.first_deadline is None:
                t.first_deadline = mark
            if evaluated["success"] and t.first_success is None:
                t.first_success = mark
                stop = t.args.until_success
        limit = getattr(t.args, "time_limit_s", None)  # absent in run.json of older runs
        if limit is not None and time.time() - T_START > limit:
            stop = True
        t.append_history(it, episode_logs, evaluated)
        if (it + 1) % t.checkpoint_interval == 0 or it + 1 == total_it or stop:
            t.save_latest()
        if not t.args.quiet:
            print(t.progress_line(it, total_it, episode_logs, evaluated), flush=True)
        return t.agree_on_stop(stop)


class RunDir:
    """The run directory one run owns: created (or taken empty) and locked for the run's life."""

    LOCK = ".truss-train.lock"

    def __init__(self, path: Path, created: list[Path], fresh: bool, fd: int):
        self.path, self.created, self.fresh, self.fd = path, created, fresh, fd

    @classmethod
    def claim(cls, out: str | Path | None, default: Path, fresh: bool) -> RunDir:
        """--out (made if missing, else it must be empty unless resuming), or a new directory
        named after `default` (-2, -3, ... when another run took that name in the same second)."""
        if out is None:
            for n in range(1, 10_000):
                path = default if n == 1 else default.with_name(f"{default.name}-{n}")
                created = cls._missing_parents(path)
                try:
                    path.mkdir(parents=True)
                    break
                except FileExistsError:
                    continue
                except OSError as err:
                    raise UsageError(f"cannot create the run directory {path}: {err.strerror}") from None
        else:
            path = Path(out)
            created = cls._missing_parents(path)
            try:
                path.mkdir(parents=True)
            except FileExistsError:
                created = []
                if not path.is_dir():
                    raise UsageError(f"--out is not a directory: {out}") from None
            except OSError as err:
                raise UsageError(f"--out {out}: cannot create the run directory: {err.strerror}") from None
        fd = cls._lock(path, "--out" if fresh else "--resume")
        run = cls(path, created, fresh, fd)
        if fresh and any(p.name != cls.LOCK for p in path.iterdir()):
            run.release()
            raise UsageError(f"--out directory is not empty: {path} (use --resume to continue a run)")
        return run

    @staticmethod
    def _missing_parents(path: Path) -> list[Path]:
        """path and those of its parents that do not exist yet (innermost first)."""
        missing = []
        for p in (path, *path.parents):
            if p.exists() or p == Path(p.anchor) or str(p) == ".":
                break
            missing.append(p)
        return missing

    @classmethod
    def _lock(cls, path: Path, flag: str) -> int:
        import fcntl

        lock = path / cls.LOCK
        for _ in range(10):
            try:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise UsageError(f"{flag} {path}: cannot write in the run directory: {err.strerror}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
                os.close(fd)
                raise UsageError(
                    f"{flag} {path}: the run directory is in use by another truss-train (process {holder})"
                ) from None
            try:  # the holder before us may have removed the file: lock the one at the path
                same = os.fstat(fd).st_ino == os.stat(lock).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                return fd
            os.close(fd)
        raise UsageError(f"{flag} {path}: could not lock the run directory")

    @classmethod
    def holder(cls, path: Path) -> str | None:
        """The process id of the truss-train that holds path's lock, or None."""
        import fcntl

        try:
            fd = os.open(Path(path) / cls.LOCK, os.O_RDONLY)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            return None
        except OSError:
            return os.read(fd, 32).decode(errors="replace").strip() or "?"
        finally:
            os.close(fd)

    def has_checkpoint(self) -> bool:
        return (self.path / "checkpoint_latest.pt").is_file()

    def abandon(self) -> bool:
        """A new run that ends before its first checkpoint leaves nothing: what it created goes.
        Returns whether the directory was cleared."""
        if not self.fresh or self.has_checkpoint():
            return False
        if self.created:
            shutil.rmtree(self.path, ignore_errors=True)
            for parent in self.created[1:]:  # parents made for it, while no other run uses them
                with contextlib.suppress(OSError):
                    parent.rmdir()
        else:  # an empty directory the user gave: empty again
            for p in self.path.iterdir():
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
        self.fresh = False
        self.release()
        return True

    def release(self) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            (self.path / self.LOCK).unlink()
        os.close(self.fd)
        self.fd = None


class Trainer:
    def __init__(
        self, args, run_settings: dict | None = None, rundir: RunDir | None = None, checkpoint: dict | None = None
    ):
        """A new run (run_settings None: args checked by validate_args), or a resumed one
        (run_settings: the run's run.json, checkpoint: its checkpoint_latest.pt, loaded)."""
        import torch

        import kernels  # noqa: F401
        from envs.cases import load_case, load_case_file, load_train_settings

        self.args = args
        # under torchrun: one process per GPU (or per CPU process over gloo), each with its own
        # envs and seed; rank 0 alone evaluates, logs and saves
        self.rank, self.world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
        self.is_main = self.rank == 0
        if self.world > 1 and args.device.startswith("cuda"):
            args.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
        torch.set_num_threads(1) if args.device == "cpu" else None  # tiny networks: threads only cost
        torch.manual_seed(args.seed + self.rank)
        if run_settings is not None:
            self.case, self.settings = run_settings["_case"], run_settings["_settings"]
        else:
            self.case = (
                load_case_file(args.case_file, paper_form=args.paper_form)
                if getattr(args, "case_file", None)
                else load_case(args.case, paper_form=args.paper_form)
            )
            self.settings = load_train_settings(overrides=parse_overrides(args.set), case=self.case)
            # the run record keeps absolute paths: --resume works from any directory
            for flag in ("case_file", "init_from", "ring_control"):
                if getattr(args, flag, None):
                    setattr(args, flag, str(Path(getattr(args, flag)).resolve()))
        if args.control_weight is not None:
            self.case.reward["r1"] = self.case.reward["r2"] = args.control_weight
        self.checkpoint_interval = args.checkpoint_interval or self.settings["runner"]["save_interval"]
        self.train_friction = self.case.friction_nms if args.friction_nms is None else args.friction_nms
        self.curriculum = None
        if args.friction_curriculum is not None:
            v = parse_float_list(args.friction_curriculum, "--friction-curriculum")
            c = self.settings["curriculum"]
            self.curriculum = (v[0], v[1], int(v[2]) if len(v) == 3 else c["widen_iterations"])
        self.eval_frictions = (
            [self.curriculum[0], 0.5 * (self.curriculum[0] + self.curriculum[1]), self.curriculum[1]]
            if self.curriculum
            else [self.train_friction]
        )
        self.run_dir = None  # the claim on the directory (rank 0 only)
        if self.is_main:
            self.run_dir = rundir or RunDir.claim(args.out, self.default_rundir(), fresh=run_settings is None)
            self.rundir = self.run_dir.path
        else:
            self.rundir = Path(args.out) if args.out else self.default_rundir()
        try:
            self._build(args, run_settings, checkpoint)
        except BaseException:
            if self.run_dir is not None:  # a start that fails leaves no directory behind
                self.run_dir.abandon()
                self.run_dir.release()
            raise

    def _build(self, args, run_settings, checkpoint) -> None:
        init_warp()  # without Warp's CUDA-driver line on a CPU machine
        self.env = self.make_env()
        self.cfg = self.make_rsl_rl_config()
        from train.runner import TrussRunner

        self.runner = TrussRunner(
            self.env,
            copy.deepcopy(self.cfg),
            log_dir=str(self.rundir) if self.is_main else None,
            device=args.device,
            hooks=TrainingHooks(self),
        )
        self.env_steps = 0
        self.run_time = 0.0
        self.best = {"score": math.inf, "iteration": None, "deployments": None}
        self.first_success = None  # the first evaluation that met the success criterion
        self.first_deadline = None  # the first that latched within t_d +- 0.5 s at every friction
        self.initial_evaluation = None
        if checkpoint is not None:
            self.restore(checkpoint)  # the checkpoint has every weight: --init-from is not read again
        elif args.init_from:
            self.load_initial_weights(args.init_from)
        if not self.is_main:
            return
        record = {k: v for k, v in (run_settings or self.run_record()).items() if not k.startswith("_")}
        if run_settings is not None:
            record["args"] = {**record["args"], "iterations": args.iterations}  # a resume may extend the run
        with atomic_write(self.rundir / "run.json") as f:
            json.dump(record, f, indent=1, default=str)

    # what a structure (section, ring) defines -------------------------------------------------
    def default_rundir(self) -> Path:
        return Path(f"runs/case{self.args.case}-{datetime.datetime.now():%Y%m%d-%H%M%S}")

    def make_env(self):
        from envs.section_env import SectionDeployEnv

        return SectionDeployEnv(
            self.case,
            self.args.num_envs,
            device=self.args.device,
            seed=self.args.seed + self.rank,
            friction_nms=self.train_friction,
            desync=True,
            critic_friction=self.curriculum is not None and self.settings["curriculum"]["critic_friction"],
        )

    def make_rsl_rl_config(self) -> dict:
        return rsl_rl_config(self.case, self.settings, self.args.steps_per_env)

    def load_initial_weights(self, path) -> None:
        """--init-from: the actor and critic (with their normalizers), not the optimizer."""
        loaded = check_init_from(path, bool(self.case.observation.get("actor_time")), "section")
        try:
            self.runner.alg.actor.load_state_dict(loaded["actor_state_dict"])
            self.runner.alg.critic.load_state_dict(loaded["critic_state_dict"])
        except (RuntimeError, KeyError, TypeError, AttributeError) as err:
            raise UsageError(
                f"--init-from: {path} does not fit this case's actor and critic ({first_line(err)})"
            ) from None

    def run_record(self) -> dict:
        return {
            "args": vars(self.args),
            "case": self.case.raw,
            "variant_note": self.case.variant_note,
            "paper_form": self.case.paper_form,
            "settings": self.settings,
            "rsl_rl": self.cfg,
        }

    # evaluation ------------------------------------------------------------------------------
    def policy_fn(self):
        """The deterministic policy (the exports' output) as a CPU copy: the evaluation is a few
        envs stepped 300 times, where a GPU would only add launch latency."""
        policy = self.runner.alg.get_policy()
        mlp, normalizer = copy.deepcopy(policy.mlp).cpu().eval(), copy.deepcopy(policy.obs_normalizer).cpu().eval()
        return lambda obs: policy.distribution.deterministic_output(mlp(normalizer(obs)))

    def evaluate_current(self, frictions=None) -> dict:
        from envs.evaluate import deployment_score, evaluate

        deployments = evaluate(
            self.policy_fn(), self.case, frictions or self.eval_frictions, device="cpu", geometry=self.env.geometry
        )
        scores = [deployment_score(d, self.case.cost, self.env.geometry.deploy_time_s) for d in deployments]
        deadline = all(d.latched and abs(d.t_latch_s - self.env.geometry.deploy_time_s) <= 0.5 for d in deployments)
        return {
            "score": max(scores),
            "success": all(d.success for d in deployments),
            "deadline_met": deadline,
            "deployments": [d.summary() for d in deployments],
        }

    def agree_on_stop(self, stop: bool) -> bool:
        """Rank 0's decision, on every rank (they must leave the loop together)."""
        if self.world == 1:
            return stop
        import torch

        flag = torch.tensor([1 if stop else 0])
        torch.distributed.broadcast(flag, src=0)
        return bool(flag.item())

    # state -----------------------------------------------------------------------------------
    def infos(self) -> dict:
        import torch

        return {
            "env_state": self.env.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "env_steps": self.env_steps,
            "run_time": self.run_time,
            "best": self.best,
            "first_success": self.first_success,
            "first_deadline": self.first_deadline,
            "initial_evaluation": self.initial_evaluation,
            "logger_sums": (self.runner.logger.cur_reward_sum.clone(), self.runner.logger.cur_episode_length.clone()),
        }

    def save_latest(self) -> None:
        self.runner.save(str(self.rundir / "checkpoint_latest.pt"), infos=self.infos())

    def restore(self, loaded: dict) -> None:
        """The whole run's state from a checkpoint (checked by load_checkpoint)."""
        import torch

        where = self.rundir / "checkpoint_latest.pt"
        try:
            self.runner.alg.load(loaded, None, strict=True)
            info = loaded["infos"]
            self.env.load_state_dict(info["env_state"])
            torch.set_rng_state(info["torch_rng"])
            if info["cuda_rng"] is not None and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(info["cuda_rng"])
            self.env_steps, self.run_time = info["env_steps"], info["run_time"]
            self.best, self.first_success = info["best"], info["first_success"]
            self.first_deadline, self.initial_evaluation = info["first_deadline"], info["initial_evaluation"]
            self.runner.logger.cur_reward_sum.copy_(info["logger_sums"][0])
            self.runner.logger.cur_episode_length.copy_(info["logger_sums"][1])
        except (RuntimeError, KeyError, TypeError, ValueError, IndexError, AttributeError) as err:
            raise UsageError(f"--resume: {where} does not fit the run of its run.json ({first_line(err)})") from None
        self.runner.current_learning_iteration = loaded["iter"]
        history = self.rundir / "history.csv"  # rows after the checkpoint (a kill -9) are redone
        if history.is_file():
            lines = history.read_text().splitlines(keepends=True)
            keep = [lines[0]] + [
                ln for ln in lines[1:] if ln.split(",")[0].isdigit() and int(ln.split(",")[0]) <= loaded["iter"]
            ]
            with atomic_write(history) as f:
                f.write("".join(keep))

    HISTORY_COLUMNS = (
        "iteration",
        "episodes",
        "env_steps",
        "train_time_s",
        "mean_return",
        "eval_score",
        "eval_t_latch_s",
        "eval_latch_velocity_rad_s",
        "eval_success",
    )

    def append_history(self, it, episode_logs, evaluated) -> None:
        """One row per iteration in RUNDIR/history.csv (reward against episode, for plots)."""
        import statistics

        path = self.rundir / "history.csv"
        rew = self.runner.logger.rewbuffer
        d = evaluated["deployments"] if evaluated else []
        worst = max(d, key=lambda x: abs(x["t_latch_s"] - 10.0) if x["latched"] else 1e9) if d else None
        row = [
            it + 1,
            self.env_steps / self.env.max_episode_length,
            self.env_steps,
            self.run_time,
            statistics.mean(rew) / self.case.reward["scale"] if rew else math.nan,
            evaluated["score"] if evaluated else math.nan,
            worst["t_latch_s"] if worst else math.nan,
            worst["latch_velocity_rad_s"] if worst else math.nan,
            int(evaluated["success"]) if evaluated else "",
        ]
        new = not path.exists()
        with path.open("a") as f:
            if new:
                f.write(",".join(self.HISTORY_COLUMNS) + "\n")
            f.write(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row) + "\n")

    # progress --------------------------------------------------------------------------------
    def progress_line(self, it, total_it, episode_logs, evaluated) -> str:
        import statistics

        done = it + 1 - self.start_iteration
        left = (time.time() - self.resume_time) / max(done, 1) * (total_it - it - 1)
        rate = self.env_steps / max(self.run_time, 1e-9)
        rew = self.runner.logger.rewbuffer
        parts = [
            f"it {it + 1}/{total_it}",
            f"{rate:.3g} steps/s",
            f"return {statistics.mean(rew) / self.case.reward['scale']:.1f}" if rew else "return -",
        ]
        latch = [e["/deploy/latch_time_s"] for e in episode_logs if "/deploy/latch_time_s" in e]
        if latch:
            succ = statistics.mean(e["/deploy/success"] for e in episode_logs)
            parts.append(f"train latch {statistics.mean(latch):.2f} s ({100 * succ:.0f}% ok)")
        if evaluated:
            d = evaluated["deployments"]
            tl = "/".join("-" if not x["latched"] else f"{x['t_latch_s']:.2f}" for x in d)
            vl = "/".join("-" if not x["latched"] else f"{x['latch_velocity_rad_s']:.3f}" for x in d)
            parts.append(f"eval {tl} s @ {vl} rad/s score {evaluated['score']:.2f}")
        parts.append(f"best {self.best['score']:.2f}@{self.best['iteration']}")
        parts.append(f"left {datetime.timedelta(seconds=int(left))}")
        if self.curriculum:
            parts.append(f"friction [{self.env.friction_range_nms[0]:.5f}, {self.env.friction_range_nms[1]:.5f}]")
        return " | ".join(parts)

    # the run ---------------------------------------------------------------------------------
    def run(self, iterations_total: int) -> dict:
        """Train to iterations_total and export. A SIGINT or SIGTERM, from the first evaluation
        to the export, stops at the next safe point (train.runner.Interrupted); a failure before
        the first checkpoint removes the run directory; the lock is given back at the end."""
        try:
            with self.runner.deferred_signals():
                return self._run(iterations_total)
        except BaseException:
            if self.run_dir is not None:
                self.run_dir.abandon()
            raise
        finally:
            if self.run_dir is not None:
                self.run_dir.release()

    def _run(self, iterations_total: int) -> dict:
        from train.runner import Interrupted

        if self.is_main and self.runner.current_learning_iteration == 0 and self.initial_evaluation is None:
            self.initial_evaluation = self.evaluate_current()
        if self.runner.stop_signal is not None:
            raise Interrupted(self.runner.stop_signal, "the first evaluation")
        self.start_iteration = self.runner.current_learning_iteration
        self.resume_time = time.time()
        remaining = iterations_total - self.start_iteration
        print(
            f"case {self.case.number}{' (paper form)' if self.case.paper_form else ''}: {self.env.num_envs} envs"
            f"{f' per process x {self.world}' if self.world > 1 else ''} on "
            f"{self.args.device}, iterations {self.start_iteration + 1}..{iterations_total}, run dir {self.rundir}",
            flush=True,
        )
        if remaining > 0:
            self.runner.learn(remaining)
        return self.finish()

    def interrupted_message(self, stop) -> str:
        """The one line for a run stopped by a signal: what is kept and how to go on."""
        if self.run_dir is not None and not self.run_dir.has_checkpoint():
            return (
                f"error: interrupted by {stop} during {stop.phase}, before the first checkpoint; "
                f"removed the run directory {self.rundir} (nothing to resume)"
            )
        return (
            f"error: interrupted by {stop} during {stop.phase} after iteration "
            f"{self.runner.current_learning_iteration}; checkpoint {self.rundir / 'checkpoint_latest.pt'}; "
            f"continue with truss-train --resume {self.rundir}"
        )

    def summary_record(self) -> dict:
        return {
            "case": self.case.number,
            "paper_form": self.case.paper_form,
            "num_envs": self.env.num_envs,
            "device": self.args.device,
            "seed": self.args.seed,
            "iterations": self.runner.current_learning_iteration,
            "env_steps": self.env_steps,
            "train_time_s": self.run_time,
            "wall_clock_s": time.time() - T_START,
            "best": self.best,
            "first_success": self.first_success,
            "first_deadline": self.first_deadline,
            "initial_evaluation": self.initial_evaluation,
            "variant_note": self.case.variant_note,
            "train_friction_nms": self.train_friction,
        }

    def export(self, out_dir: Path) -> Path:
        """TorchScript, ONNX and policy.json of the current actor."""
        from train.export import export_policy

        return export_policy(
            self.runner,
            out_dir,
            self.case,
            self.env.geometry,
            extra={
                "best_iteration": self.best["iteration"],
                "best_score": self.best["score"],
                "train_friction_nms": self.train_friction,
                "curriculum": self.curriculum,
            },
        )

    def finish(self) -> dict:
        if self.world == 1:
            return self.finish_main()
        import torch

        print(f"rank {self.rank}/{self.world}: parameters {self.runner.parameter_digest()} at the end", flush=True)
        summary = self.finish_main() if self.is_main else {}
        # the other ranks wait for rank 0's export and leave the process group together: a rank
        # that exits with the group alive aborts (gloo), and torchrun then stops rank 0 mid-export
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
        return summary

    def finish_main(self) -> dict:
        """Rank 0's end of a run: the best policy tested, exported, summarized."""
        best_path = self.rundir / "model_best.pt"
        summary = self.summary_record()
        if best_path.is_file():
            import torch

            best = torch.load(best_path, weights_only=False, map_location=self.args.device)
            self.runner.alg.actor.load_state_dict(best["actor_state_dict"])
            tests = sorted(set(self.case.test_friction_nms) | set(self.eval_frictions))
            summary["test"] = self.evaluate_current(tests)
            self.export_atomically(self.rundir / "exported")
        with atomic_write(self.rundir / "summary.json") as f:
            json.dump(summary, f, indent=1, default=float)
        self.print_summary(summary)
        return summary

    def export_atomically(self, out_dir: Path) -> None:
        """Export into a fresh directory beside out_dir and put it in place whole: a crash or a
        signal during the export never leaves a part of one (--resume exports again)."""
        from train.export import quiet_torch
        from train.runner import Interrupted

        tmp = Path(tempfile.mkdtemp(prefix=".exported-", dir=self.rundir))
        try:
            with quiet_torch():  # the exporters' log lines and warnings are not the user's business
                self.export(tmp)
            if self.runner.stop_signal is not None:
                raise Interrupted(self.runner.stop_signal, "the export")
            os.chmod(tmp, 0o755)
            if out_dir.exists():
                old = Path(tempfile.mkdtemp(prefix=".exported-old-", dir=self.rundir))
                os.replace(out_dir, old / "exported")
                os.replace(tmp, out_dir)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, out_dir)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def print_summary(self, s: dict) -> None:
        fd, fs = s["first_deadline"], s["first_success"]
        if fd:
            print(f"deadline first met at iteration {fd['iteration']} ({fd['episodes']:.0f} episodes)")
        if fs:
            print(
                f"first success at iteration {fs['iteration']} ({fs['episodes']:.0f} episodes, "
                f"{fs['wall_clock_s']:.1f} s wall-clock)"
            )
        else:
            print("the success criterion was not met")
        if "test" in s:
            print(f"best policy (iteration {s['best']['iteration']}), exported to {self.rundir / 'exported'}:")
            print(f"{'friction N m s':>15} {'latch s':>8} {'v rad/s':>8} {'ok':>3}")
            for d in s["test"]["deployments"]:
                print(
                    f"{d['friction_nms']:>15.5f} {d['t_latch_s']:>8.3f} {d['latch_velocity_rad_s']:>8.4f} "
                    f"{'yes' if d['success'] else 'no':>3}"
                )


def first_line(err: BaseException, limit: int = 100) -> str:
    text = str(err).strip().splitlines()
    return (text[0] if text else type(err).__name__)[:limit]


def load_checkpoint(path, flag: str) -> dict:
    """A truss-train checkpoint (model_best.pt, checkpoint_latest.pt), or one line naming the
    file and what was expected: a TorchScript export, an empty, truncated or foreign file."""
    import zipfile

    import torch

    path = Path(path)
    expected = "a truss-train checkpoint (RUNDIR/model_best.pt or checkpoint_latest.pt)"
    if not path.is_file():
        raise UsageError(f"{flag}: checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise UsageError(f"{flag}: {path} is empty; expected {expected}")
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                if any(n.endswith("constants.pkl") or "/code/" in n for n in z.namelist()):
                    raise UsageError(
                        f"{flag}: {path} is a TorchScript export (exported/policy.pt); expected {expected}"
                    )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            saved = torch.load(path, weights_only=False, map_location="cpu")
    except UsageError:
        raise
    except Exception as err:  # noqa: BLE001  (any unreadable file is bad input)
        raise UsageError(
            f"{flag}: {path} cannot be read as a checkpoint (damaged, truncated or another kind of "
            f"file: {type(err).__name__}); expected {expected}"
        ) from None
    if not isinstance(saved, dict) or not all(
        isinstance(saved.get(k), dict) for k in ("actor_state_dict", "critic_state_dict")
    ):
        raise UsageError(f"{flag}: {path} holds no actor_state_dict and critic_state_dict; expected {expected}")
    for part in ("actor_state_dict", "critic_state_dict"):
        for key, value in saved[part].items():
            if not isinstance(value, torch.Tensor):
                raise UsageError(f"{flag}: {path}: {part} {key!r} is not a tensor; expected {expected}")
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                raise UsageError(f"{flag}: {path}: {part} {key!r} holds NaN or inf (a damaged checkpoint)")
    return saved


def check_init_from(path, actor_time: bool, structure: str = "ring") -> dict:
    """--init-from: a checkpoint whose actor takes the case's inputs (before any simulation).
    Section training takes a section run's; ring training a section run's or a ring run's."""
    saved = load_checkpoint(path, "--init-from")
    actor = saved["actor_state_dict"]
    if structure == "section" and "context.weight" in actor:
        raise UsageError(
            f"--init-from: {path} is a ring run's checkpoint; section training takes a section "
            f"run's (RUNDIR/model_best.pt)"
        )
    w = actor.get("mlp.shared.0.weight")
    want = 2 + int(actor_time)
    if not hasattr(w, "shape") or len(w.shape) != 2 or w.shape[1] != want:
        got = w.shape[1] if hasattr(w, "shape") and len(w.shape) == 2 else None
        raise UsageError(f"--init-from: expected the paper's actor with {want} inputs (the case's), got {got}: {path}")
    return saved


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


def resume(trainer_class, args, given=frozenset(("resume",))) -> dict:
    """--resume RUNDIR: the run's own arguments, case and settings (run.json), from its last
    checkpoint; --iterations sets a new total (to extend the run), --quiet silences it."""
    extra = sorted(set(given) - set(RESUME_FLAGS))
    if extra:
        flags = ", ".join("--" + f.replace("_", "-") for f in extra)
        raise UsageError(
            f"--resume continues a run with the settings of its run.json and takes only --iterations "
            f"and --quiet; got {flags}"
        )
    rundir = Path(args.resume)
    record = read_run_record(rundir)
    run_dir = None
    if int(os.environ.get("RANK", "0")) == 0:  # under torchrun, rank 0 alone writes in the run
        run_dir = RunDir.claim(rundir, rundir, fresh=False)  # no other truss-train may write in it meanwhile
    try:
        resumed, checkpoint = resumed_run(args, given, rundir, record)
    except BaseException:
        if run_dir is not None:
            run_dir.release()
        raise
    return start(trainer_class, resumed, run_settings=record, rundir=run_dir, checkpoint=checkpoint)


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


@contextlib.contextmanager
def stop_on_signals():
    """While a run starts (before its own handlers): SIGINT or SIGTERM stop it at once, cleanly
    (a start that stops leaves no run directory)."""
    from train.runner import Interrupted

    def handler(signum, _frame):
        raise Interrupted(signum, "the start")

    if threading_main():
        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    else:
        old = {}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _body(argv):
    args = build_parser().parse_args(argv)
    from train.train_ring import main_ring, wants_ring

    if wants_ring(args):
        return main_ring(args, given_flags(argv))
    if args.resume is not None:
        return resume(Trainer, args, given_flags(argv))
    case, _ = validate_args(args)
    if args.init_from is not None:
        check_init_from(args.init_from, bool(case.observation.get("actor_time")), "section")
    return start(Trainer, args)


def start(trainer_class, args, **resumed) -> dict:
    """Build the trainer (it claims the run directory) and train. A signal while it starts ends
    it with one line and no directory left; later ones stop it at the next safe point."""
    from train.runner import Interrupted

    with stop_on_signals():
        try:
            trainer = trainer_class(args, **resumed)
        except Interrupted as stop:
            kept = "the run is as its last checkpoint left it" if resumed else "nothing was saved"
            print(f"error: interrupted by {stop} during {stop.phase}; {kept}", file=sys.stderr, flush=True)
            raise SystemExit(130 if stop.signum == signal.SIGINT else 143) from None
        try:
            return trainer.run(args.iterations)
        except Interrupted as stop:
            print(trainer.interrupted_message(stop), file=sys.stderr, flush=True)
            raise SystemExit(130 if stop.signum == signal.SIGINT else 143) from None


def main(argv=None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
