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
"""

from __future__ import annotations

import argparse
import copy
import datetime
import json
import math
import os
import sys
import time
from pathlib import Path

from train.cli import UsageError, parse_float_list, run_main

T_START = time.time()


# --- settings --------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="truss-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--case", type=int, help="training case of Table 4 (1-9; 4 and 5 train as case 3)")
    p.add_argument("--case-file", default=None, help="a case TOML of one's own (in the format of assets/cases)")
    p.add_argument("--paper-form", action="store_true", help="train the case exactly as printed (no variant)")
    p.add_argument("--num-envs", type=int, help="parallel environments; under torchrun, per process (per GPU)")
    p.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    p.add_argument("--iterations", type=int, default=600, help="PPO iterations (default 600)")
    p.add_argument("--steps-per-env", type=int, default=None, help="rollout length per iteration (default: assets/train.toml)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (default runs/caseN-<time>)")
    p.add_argument("--friction-curriculum", default=None, metavar="LOW,HIGH[,ITERS]",
                   help="draw per-env friction [N m s] from a range widening to [LOW, HIGH] over ITERS iterations")
    p.add_argument("--friction-nms", type=float, default=None, help="train at this friction instead of the case's")
    p.add_argument("--control-weight", type=float, default=None, help="set the control weights R1 = R2 (cost 2, 3)")
    p.add_argument("--init-from", default=None, help="start from this checkpoint's actor and critic (fine-tuning)")
    p.add_argument("--until-success", action="store_true", help="stop at the first policy that meets the success criterion")
    p.add_argument("--time-limit-s", type=float, default=None,
                   help="stop after the iteration that passes this wall-clock time from the start, then export as usual")
    p.add_argument("--checkpoint-interval", type=int, default=10, help="iterations between checkpoint_latest.pt writes")
    p.add_argument("--resume", default=None, metavar="RUNDIR", help="continue an interrupted run from its checkpoint")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a setting of assets/train.toml (TOML value), e.g. --set ppo.entropy_coef=0")
    p.add_argument("--quiet", action="store_true", help="no progress line per iteration")
    p.add_argument("--structure", default="section", help="section (default) or ring: the full ring (train.train_ring)")
    p.add_argument("--sections", type=int, default=None, help="ring: number of sections (default: assets/ring.toml)")
    p.add_argument("--motor-layout", default=None, help="ring: one or two motors (default: assets/ring.toml)")
    p.add_argument("--ring-control", default=None, metavar="FILE",
                   help="ring: train a whole-ring controller from scratch for the design and rings of FILE "
                        "(assets/ring-control/*.toml)")
    return p


def validate_args(args) -> None:
    """Every flag checked before any work: one-line errors naming the flag and the value."""
    from envs.cases import CASE_NUMBERS

    if args.resume is not None:
        return
    from envs.cases import load_case, load_case_file

    if args.case_file is not None:
        args.case = load_case_file(args.case_file).number  # fails here on any bad key or value
    if args.case is None:
        raise UsageError("--case is required (1-9)")
    if args.case not in CASE_NUMBERS:
        raise UsageError(f"unknown case {args.case} (known: 1-9)")
    load_case(args.case, paper_form=args.paper_form)
    if args.num_envs is None or args.num_envs < 1:
        raise UsageError(f"--num-envs must be >= 1, got {args.num_envs}")
    if args.iterations < 1:
        raise UsageError(f"--iterations must be >= 1, got {args.iterations}")
    if args.steps_per_env is not None and args.steps_per_env < 1:
        raise UsageError(f"--steps-per-env must be >= 1, got {args.steps_per_env}")
    if args.time_limit_s is not None and not (math.isfinite(args.time_limit_s) and args.time_limit_s > 0):
        raise UsageError(f"--time-limit-s must be a number of seconds > 0, got {args.time_limit_s!r}")
    if args.checkpoint_interval < 1:
        raise UsageError(f"--checkpoint-interval must be >= 1, got {args.checkpoint_interval}")
    for flag in ("friction_nms", "control_weight"):
        v = getattr(args, flag)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise UsageError(f"--{flag.replace('_', '-')} must be finite and >= 0, got {v!r}")
    if args.friction_curriculum is not None:
        values = parse_float_list(args.friction_curriculum, "--friction-curriculum")
        if len(values) not in (2, 3) or values[0] < 0 or values[1] < values[0]:
            raise UsageError(f"--friction-curriculum must be LOW,HIGH[,ITERS] with 0 <= LOW <= HIGH, "
                             f"got {args.friction_curriculum!r}")
        if len(values) == 3 and (values[2] < 1 or values[2] != int(values[2])):
            raise UsageError(f"--friction-curriculum ITERS must be an integer >= 1, got {values[2]!r}")
    if args.init_from is not None and not Path(args.init_from).is_file():
        raise UsageError(f"--init-from checkpoint not found: {args.init_from}")
    if args.device != "cpu" and not args.device.startswith("cuda"):
        raise UsageError(f"--device must be cpu or cuda[:N], got {args.device!r}")
    from envs.cases import load_train_settings

    load_train_settings(overrides=parse_overrides(args.set))  # unknown keys and bad values fail here
    if args.out is not None and Path(args.out).exists() and any(Path(args.out).iterdir()):
        raise UsageError(f"--out directory is not empty: {args.out} (use --resume to continue a run)")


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
    actor = {"class_name": "envs.actor:PaperActor", "activation": runner["activation"], **{
        k: v for k, v in case.actor.items() if v is not None}}
    return {
        "num_steps_per_env": steps_per_env or runner["num_steps_per_env"],
        "save_interval": 10**9,  # checkpoints are written by the hooks
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {"class_name": "PPO", **ppo},
        "actor": actor,
        "critic": {"class_name": "MLPModel", "hidden_dims": runner["critic_hidden_dims"],
                   "activation": runner["activation"], "obs_normalization": True},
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
            mark = {"iteration": it + 1, "wall_clock_s": time.time() - T_START, "train_time_s": t.run_time,
                    "env_steps": t.env_steps, "episodes": t.env_steps / t.env.max_episode_length,
                    "deployments": evaluated["deployments"]}
            if evaluated["deadline_met"] and t.first_deadline is None:
                t.first_deadline = mark
            if evaluated["success"] and t.first_success is None:
                t.first_success = mark
                stop = t.args.until_success
        limit = getattr(t.args, "time_limit_s", None)  # absent in run.json of older runs
        if limit is not None and time.time() - T_START > limit:
            stop = True
        t.append_history(it, episode_logs, evaluated)
        if (it + 1) % t.args.checkpoint_interval == 0 or it + 1 == total_it or stop:
            t.save_latest()
        if not t.args.quiet:
            print(t.progress_line(it, total_it, episode_logs, evaluated), flush=True)
        return t.agree_on_stop(stop)


class Trainer:
    def __init__(self, args, run_settings: dict | None = None):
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
        self.case = (load_case_file(args.case_file, paper_form=args.paper_form) if getattr(args, "case_file", None)
                     else load_case(args.case, paper_form=args.paper_form))
        if args.control_weight is not None:
            self.case.reward["r1"] = self.case.reward["r2"] = args.control_weight
        self.settings = load_train_settings(overrides=parse_overrides(args.set))
        self.train_friction = self.case.friction_nms if args.friction_nms is None else args.friction_nms
        self.curriculum = None
        if args.friction_curriculum is not None:
            v = parse_float_list(args.friction_curriculum, "--friction-curriculum")
            c = self.settings["curriculum"]
            self.curriculum = (v[0], v[1], int(v[2]) if len(v) == 3 else c["widen_iterations"])
        self.eval_frictions = ([self.curriculum[0], 0.5 * (self.curriculum[0] + self.curriculum[1]),
                                self.curriculum[1]] if self.curriculum else [self.train_friction])
        self.rundir = Path(args.out) if args.out else self.default_rundir()
        if self.is_main:
            self.rundir.mkdir(parents=True, exist_ok=True)
        self.env = self.make_env()
        self.cfg = self.make_rsl_rl_config()
        from train.runner import TrussRunner

        self.runner = TrussRunner(self.env, copy.deepcopy(self.cfg), log_dir=str(self.rundir) if self.is_main else None,
                                  device=args.device, hooks=TrainingHooks(self))
        self.env_steps = 0
        self.run_time = 0.0
        self.best = {"score": math.inf, "iteration": None, "deployments": None}
        self.first_success = None  # the first evaluation that met the success criterion
        self.first_deadline = None  # the first that latched within t_d +- 0.5 s at every friction
        self.initial_evaluation = None
        if args.init_from:
            self.load_initial_weights(torch.load(args.init_from, weights_only=False, map_location=args.device))
        if not self.is_main:
            return
        with (self.rundir / "run.json").open("w") as f:
            json.dump(run_settings or self.run_record(), f, indent=1, default=str)

    # what a structure (section, ring) defines -------------------------------------------------
    def default_rundir(self) -> Path:
        return Path(f"runs/case{self.args.case}-{datetime.datetime.now():%Y%m%d-%H%M%S}")

    def make_env(self):
        from envs.section_env import SectionDeployEnv

        return SectionDeployEnv(self.case, self.args.num_envs, device=self.args.device,
                                seed=self.args.seed + self.rank, friction_nms=self.train_friction, desync=True,
                                critic_friction=self.curriculum is not None
                                and self.settings["curriculum"]["critic_friction"])

    def make_rsl_rl_config(self) -> dict:
        return rsl_rl_config(self.case, self.settings, self.args.steps_per_env)

    def load_initial_weights(self, loaded: dict) -> None:
        """--init-from: the actor and critic (with their normalizers), not the optimizer."""
        self.runner.alg.actor.load_state_dict(loaded["actor_state_dict"])
        self.runner.alg.critic.load_state_dict(loaded["critic_state_dict"])

    def run_record(self) -> dict:
        return {"args": vars(self.args), "case": self.case.raw, "variant_note": self.case.variant_note,
                "paper_form": self.case.paper_form, "settings": self.settings, "rsl_rl": self.cfg}

    # evaluation ------------------------------------------------------------------------------
    def policy_fn(self):
        """The deterministic policy (the exports' output) as a CPU copy: the evaluation is a few
        envs stepped 300 times, where a GPU would only add launch latency."""
        policy = self.runner.alg.get_policy()
        mlp, normalizer = copy.deepcopy(policy.mlp).cpu().eval(), copy.deepcopy(policy.obs_normalizer).cpu().eval()
        return lambda obs: policy.distribution.deterministic_output(mlp(normalizer(obs)))

    def evaluate_current(self, frictions=None) -> dict:
        from envs.evaluate import deployment_score, evaluate

        deployments = evaluate(self.policy_fn(), self.case, frictions or self.eval_frictions, device="cpu",
                               geometry=self.env.geometry)
        scores = [deployment_score(d, self.case.cost, self.env.geometry.deploy_time_s) for d in deployments]
        deadline = all(d.latched and abs(d.t_latch_s - self.env.geometry.deploy_time_s) <= 0.5 for d in deployments)
        return {"score": max(scores), "success": all(d.success for d in deployments), "deadline_met": deadline,
                "deployments": [d.summary() for d in deployments]}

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

        return {"env_state": self.env.state_dict(), "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "env_steps": self.env_steps, "run_time": self.run_time, "best": self.best,
                "first_success": self.first_success, "first_deadline": self.first_deadline,
                "initial_evaluation": self.initial_evaluation,
                "logger_sums": (self.runner.logger.cur_reward_sum.clone(), self.runner.logger.cur_episode_length.clone())}

    def save_latest(self) -> None:
        self.runner.save(str(self.rundir / "checkpoint_latest.pt"), infos=self.infos())

    def restore(self, path: Path) -> None:
        import torch

        loaded = torch.load(path, weights_only=False, map_location=self.args.device)
        self.runner.alg.load(loaded, None, strict=True)
        self.runner.current_learning_iteration = loaded["iter"]
        info = loaded["infos"]
        self.env.load_state_dict(info["env_state"])
        torch.set_rng_state(info["torch_rng"])
        if info["cuda_rng"] is not None:
            torch.cuda.set_rng_state_all(info["cuda_rng"])
        self.env_steps, self.run_time = info["env_steps"], info["run_time"]
        self.best, self.first_success, self.first_deadline = info["best"], info["first_success"], info["first_deadline"]
        self.initial_evaluation = info["initial_evaluation"]
        self.runner.logger.cur_reward_sum.copy_(info["logger_sums"][0])
        self.runner.logger.cur_episode_length.copy_(info["logger_sums"][1])
        history = self.rundir / "history.csv"  # rows after the checkpoint (a kill -9) are redone
        if history.is_file():
            lines = history.read_text().splitlines(keepends=True)
            keep = [lines[0]] + [ln for ln in lines[1:] if int(ln.split(",")[0]) <= loaded["iter"]]
            history.write_text("".join(keep))

    HISTORY_COLUMNS = ("iteration", "episodes", "env_steps", "train_time_s", "mean_return", "eval_score",
                       "eval_t_latch_s", "eval_latch_velocity_rad_s", "eval_success")

    def append_history(self, it, episode_logs, evaluated) -> None:
        """One row per iteration in RUNDIR/history.csv (reward against episode, for plots)."""
        import statistics

        path = self.rundir / "history.csv"
        rew = self.runner.logger.rewbuffer
        d = evaluated["deployments"] if evaluated else []
        worst = max(d, key=lambda x: abs(x["t_latch_s"] - 10.0) if x["latched"] else 1e9) if d else None
        row = [it + 1, self.env_steps / self.env.max_episode_length, self.env_steps, self.run_time,
               statistics.mean(rew) / self.case.reward["scale"] if rew else math.nan,
               evaluated["score"] if evaluated else math.nan,
               worst["t_latch_s"] if worst else math.nan, worst["latch_velocity_rad_s"] if worst else math.nan,
               int(evaluated["success"]) if evaluated else ""]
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
        parts = [f"it {it + 1}/{total_it}", f"{rate:.3g} steps/s",
                 f"return {statistics.mean(rew) / self.case.reward['scale']:.1f}" if rew else "return -"]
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
        from train.runner import Interrupted

        if self.is_main and self.runner.current_learning_iteration == 0 and self.initial_evaluation is None:
            self.initial_evaluation = self.evaluate_current()
        self.start_iteration = self.runner.current_learning_iteration
        self.resume_time = time.time()
        remaining = iterations_total - self.start_iteration
        print(f"case {self.case.number}{' (paper form)' if self.case.paper_form else ''}: {self.env.num_envs} envs"
              f"{f' per process x {self.world}' if self.world > 1 else ''} on "
              f"{self.args.device}, iterations {self.start_iteration + 1}..{iterations_total}, run dir {self.rundir}",
              flush=True)
        try:
            if remaining > 0:
                self.runner.learn(remaining)
        except Interrupted as stop:
            print(f"error: interrupted by {stop} after iteration {self.runner.current_learning_iteration}; "
                  f"checkpoint {self.rundir / 'checkpoint_latest.pt'}; continue with truss-train --resume {self.rundir}",
                  file=sys.stderr, flush=True)
            raise SystemExit(130 if stop.signum == 2 else 143) from None
        return self.finish()

    def summary_record(self) -> dict:
        return {"case": self.case.number, "paper_form": self.case.paper_form, "num_envs": self.env.num_envs,
                "device": self.args.device, "seed": self.args.seed, "iterations": self.runner.current_learning_iteration,
                "env_steps": self.env_steps, "train_time_s": self.run_time, "wall_clock_s": time.time() - T_START,
                "best": self.best, "first_success": self.first_success, "first_deadline": self.first_deadline,
                "initial_evaluation": self.initial_evaluation,
                "variant_note": self.case.variant_note, "train_friction_nms": self.train_friction}

    def export(self, out_dir: Path) -> Path:
        """TorchScript, ONNX and policy.json of the current actor."""
        from train.export import export_policy

        return export_policy(self.runner, out_dir, self.case, self.env.geometry,
                             extra={"best_iteration": self.best["iteration"], "best_score": self.best["score"],
                                    "train_friction_nms": self.train_friction, "curriculum": self.curriculum})

    def finish(self) -> dict:
        if self.world > 1:
            print(f"rank {self.rank}/{self.world}: parameters {self.runner.parameter_digest()} at the end", flush=True)
        if not self.is_main:
            return {}
        best_path = self.rundir / "model_best.pt"
        summary = self.summary_record()
        if best_path.is_file():
            import torch

            best = torch.load(best_path, weights_only=False, map_location=self.args.device)
            self.runner.alg.actor.load_state_dict(best["actor_state_dict"])
            tests = sorted(set(self.case.test_friction_nms) | set(self.eval_frictions))
            summary["test"] = self.evaluate_current(tests)
            self.export(self.rundir / "exported")
        with (self.rundir / "summary.json").open("w") as f:
            json.dump(summary, f, indent=1, default=float)
        self.print_summary(summary)
        return summary

    def print_summary(self, s: dict) -> None:
        fd, fs = s["first_deadline"], s["first_success"]
        if fd:
            print(f"deadline first met at iteration {fd['iteration']} ({fd['episodes']:.0f} episodes)")
        if fs:
            print(f"first success at iteration {fs['iteration']} ({fs['episodes']:.0f} episodes, "
                  f"{fs['wall_clock_s']:.1f} s wall-clock)")
        else:
            print("the success criterion was not met")
        if "test" in s:
            print(f"best policy (iteration {s['best']['iteration']}), exported to {self.rundir / 'exported'}:")
            print(f"{'friction N m s':>15} {'latch s':>8} {'v rad/s':>8} {'ok':>3}")
            for d in s["test"]["deployments"]:
                print(f"{d['friction_nms']:>15.5f} {d['t_latch_s']:>8.3f} {d['latch_velocity_rad_s']:>8.4f} "
                      f"{'yes' if d['success'] else 'no':>3}")


def _body(argv):
    args = build_parser().parse_args(argv)
    from train.train_ring import main_ring, wants_ring

    if wants_ring(args):
        return main_ring(args)
    validate_args(args)
    if args.resume is not None:
        return resume(Trainer, args.resume)
    return Trainer(args).run(args.iterations)


def resume(trainer_class, rundir) -> int:
    """--resume RUNDIR: the run's own arguments and settings (run.json), from its last checkpoint."""
    rundir = Path(rundir)
    ckpt = rundir / "checkpoint_latest.pt"
    if not (rundir / "run.json").is_file() or not ckpt.is_file():
        raise UsageError(f"--resume: no run.json and checkpoint_latest.pt in {rundir}")
    saved = json.loads((rundir / "run.json").read_text())
    resumed = argparse.Namespace(**saved["args"])
    resumed.resume, resumed.out = None, str(rundir)
    trainer = trainer_class(resumed, run_settings=saved)
    trainer.restore(ckpt)
    return trainer.run(resumed.iterations)


def main(argv=None) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
