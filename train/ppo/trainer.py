"""The training loop of truss-train: one Trainer for every structure (what differs between the
section and the ring comes from the structure's training hooks, train/structures/), and the
per-iteration work (curriculum, deterministic evaluation and best policy, checkpoints, progress)."""

from __future__ import annotations

import collections
import copy
import datetime
import json
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

import train
from envs.cases import load_case, load_case_file, load_train_settings
from train.cli import UsageError, atomic_write, init_warp, parse_float_list
from train.ppo.checkpoints import first_line
from train.ppo.evaluation_worker import EvaluationError, EvaluationWorker, pack_policy, unpack_policy
from train.ppo.export import quiet_torch
from train.ppo.run_config import parse_overrides
from train.ppo.rundir import RunDir
from train.ppo.runner import Interrupted, TrussRunner
from train.structures.base import EvalContext

T_START = train.STARTED_S  # a run's wall clock counts from the command's start, imports included


class TrainingHooks:
    """Curriculum, deterministic evaluation and best policy, checkpoints and progress.

    After each iteration its outcome (the evaluation's verdict, the best policy, the first
    success, the history row, the progress line) is recorded in order. With an evaluation
    worker (train.ppo.evaluation_worker) an iteration's evaluation runs while the next one trains,
    and its outcome is recorded one iteration later: the same verdicts, the same best policy
    (saved from a snapshot of the networks taken when it was submitted). A checkpoint, a stop
    and the run's end wait for the outstanding evaluation, so what they record is complete."""

    def __init__(self, trainer):
        self.t = trainer
        self.worker = None  # an EvaluationWorker, when the run has one (Trainer.start_worker)
        self.late = 0  # iterations between an iteration's end and its record: 1 with a worker
        self.pending = collections.deque()  # finished iterations not recorded yet, oldest first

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
            self.settle(math.inf)
            self.t.save_latest()

    def after_iteration(self, it: int, total_it: int, iteration_time: float, episode_logs: list) -> bool:
        t = self.t
        t.env_steps += t.cfg["num_steps_per_env"] * t.env.num_envs * t.world
        t.run_time += iteration_time
        if not t.is_main:  # only rank 0 evaluates, writes and prints; it decides when to stop
            return t.agree_on_stop(False)
        due = (it + 1) % t.settings["runner"]["eval_interval"] == 0 or it + 1 == total_it
        self.submit(it, total_it, episode_logs, due)
        limit = getattr(t.args, "time_limit_s", None)  # absent in run.json of older runs
        stop = limit is not None and time.time() - T_START > limit
        save = (it + 1) % t.checkpoint_interval == 0 or it + 1 == total_it
        stop = self.settle(it - self.late) or stop
        if stop or save:
            stop = self.settle(it) or stop
            t.save_latest()
        return t.agree_on_stop(stop)

    def submit(self, it: int, total_it: int, episode_logs: list, due: bool) -> None:
        """Iteration it's facts as they are now, and its evaluation started (or, without a
        worker, done)."""
        t = self.t
        rew = t.runner.logger.rewbuffer
        entry = {
            "it": it,
            "total_it": total_it,
            "episode_logs": episode_logs,
            "facts": {
                "episodes": t.env_steps / t.env.max_episode_length,
                "env_steps": t.env_steps,
                "train_time_s": t.run_time,
                "mean_return": statistics.mean(rew) / t.case.reward["scale"] if rew else math.nan,
                "friction_range_nms": t.env.friction_range_nms if t.curriculum else None,
            },
            "evaluated": None,
            "outstanding": False,
            "snapshot": None,
        }
        if due and self.worker_takes_one():
            entry["policy"] = pack_policy(t.spec.policy_module(t))
            try:
                self.worker.submit(entry["policy"], t.eval_frictions)
            except OSError as err:
                self.worker_failed(f"the evaluation worker is gone ({err})")
            entry["outstanding"], entry["snapshot"] = True, t.runner.snapshot()
        elif due:  # here (also while the worker starts: the same verdict, recorded as late)
            entry["evaluated"] = t.evaluate_current()
            entry["snapshot"] = t.runner.snapshot() if self.late else None
        self.pending.append(entry)

    def settle(self, through) -> bool:
        """Record the pending iterations up to `through`, in order, waiting for their evaluations;
        True: the run should stop (the first success of an --until-success run)."""
        stop = False
        while self.pending and self.pending[0]["it"] <= through:
            entry = self.pending.popleft()
            if entry["outstanding"]:
                entry["evaluated"] = self.outstanding_verdict(entry)
            stop = self.record(entry) or stop
        return stop

    def outstanding_verdict(self, entry: dict) -> dict:
        """The worker's verdict on the entry's policy; if the worker has died, the trainer's own
        (from here on it evaluates every iteration itself, still one iteration late)."""
        t = self.t
        if self.worker is not None:
            try:
                return self.worker.result()[1]
            except EvaluationError as err:
                self.worker_failed(str(err))
        return t.evaluate_policy(unpack_policy(entry["policy"]))

    def worker_takes_one(self) -> bool:
        """A worker that has started and lives (one that died is replaced by this process)."""
        if self.worker is None:
            return False
        try:
            return self.worker.ready
        except EvaluationError as err:
            self.worker_failed(str(err))
            return False

    def worker_failed(self, why: str) -> None:
        print(f"warning: {why}; the evaluations continue in the training process", file=sys.stderr)
        self.t.close_worker()

    def record(self, entry: dict) -> bool:
        t, it, evaluated, facts = self.t, entry["it"], entry["evaluated"], entry["facts"]
        stop = False
        if evaluated is not None:
            score = evaluated["score"]
            if score < t.best["score"]:
                t.keep_best(evaluated, it + 1, entry["snapshot"])
            mark = {
                "iteration": it + 1,
                "wall_clock_s": time.time() - T_START,  # when the verdict is known
                "train_time_s": facts["train_time_s"],
                "env_steps": facts["env_steps"],
                "episodes": facts["episodes"],
                "deployments": evaluated["deployments"],
            }
            if evaluated["deadline_met"] and t.first_deadline is None:
                t.first_deadline = mark
            if evaluated["success"] and t.first_success is None:
                t.first_success = mark
                stop = t.args.until_success
        t.append_history(it, facts, evaluated)
        if not t.args.quiet:
            print(t.progress_line(it, entry["total_it"], facts, entry["episode_logs"], evaluated), flush=True)
        return stop


class Trainer:
    """PPO on one structure's env: the run directory, the per-iteration evaluation and best
    policy, checkpoints and resume, the export and summary at the end."""

    def __init__(
        self,
        structure,
        args,
        run_settings: dict | None = None,
        rundir: RunDir | None = None,
        checkpoint: dict | None = None,
    ):
        """A new run (run_settings None: args checked by the structure's check_training_args), or
        a resumed one (run_settings: the run's run.json, checkpoint: its checkpoint_latest.pt)."""
        self.args = args
        self.structure = structure
        self.spec = structure.training(args, run_settings)  # the structure's training hooks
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
        # the ends and middle of the frictions trained on: the curriculum's, else a [mismatch]
        # range's (one friction where it pins one), else the one friction
        drawn = self.case.mismatch.friction_nms
        if self.curriculum:
            self.eval_frictions = [
                self.curriculum[0],
                0.5 * (self.curriculum[0] + self.curriculum[1]),
                self.curriculum[1],
            ]
        elif drawn:
            self.eval_frictions = sorted({drawn[0], 0.5 * (drawn[0] + drawn[1]), drawn[1]})
        else:
            self.eval_frictions = [self.train_friction]
        self.eval_frictions = self.spec.eval_frictions(self, self.eval_frictions)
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
        self.device_learner = self.uses_device_learner()
        self.env = self.make_env()
        self.stream = None  # the device learner's CUDA stream, on which its graphs are captured
        if self.device_learner and torch.device(args.device).type == "cuda" and self.settings["runner"]["cuda_graphs"]:
            from train.ppo.device_loop import TrainingStream

            self.stream = TrainingStream(args.device, self.env.wp_device)
        self.cfg = self.make_rsl_rl_config()
        if self.device_learner:
            self.cfg["algorithm"]["class_name"] = "train.ppo.device_ppo:DevicePPO"
        self.hooks = TrainingHooks(self)
        self.runner = TrussRunner(
            self.env,
            copy.deepcopy(self.cfg),
            log_dir=str(self.rundir) if self.is_main else None,
            device=args.device,
            hooks=self.hooks,
            device_learner=self.device_learner,
            stream=self.stream,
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
        else:
            self.spec.initial_weights(self)
        self.device_evaluation = None  # the per-iteration evaluation as a CUDA graph (train.ppo.device_eval)
        if self.stream is not None and self.is_main:
            env = self.spec.evaluation_env(self, args.device)
            if env is not None:
                from train.ppo.device_eval import DeviceEvaluation

                self.device_evaluation = DeviceEvaluation(self, env, self.stream)
        if not self.is_main:
            return
        record = {k: v for k, v in (run_settings or self.run_record()).items() if not k.startswith("_")}
        if run_settings is not None:
            record["args"] = {**record["args"], "iterations": args.iterations}  # a resume may extend the run
        with atomic_write(self.rundir / "run.json") as f:
            json.dump(record, f, indent=1, default=str)

    def uses_device_learner(self) -> bool:
        """[runner] learner: "device" always, "auto" on one CUDA process, "rsl-rl" never."""
        learner = self.settings["runner"]["learner"]
        if learner == "device" and self.world > 1:
            raise UsageError('[runner] learner = "device" trains in one process (torchrun: "rsl-rl" or "auto")')
        if learner == "auto":
            return torch.device(self.args.device).type == "cuda" and self.world == 1
        return learner == "device"

    # what the structure (section, ring) defines: its training hooks, one contract for both ------
    def default_rundir(self) -> Path:
        return self.spec.default_rundir(self)

    def make_env(self):
        return self.spec.make_env(self)

    def make_rsl_rl_config(self) -> dict:
        return self.spec.rsl_rl_config(self)

    def load_initial_weights(self, path) -> None:
        """--init-from: the actor and critic (with their normalizers), not the optimizer."""
        self.spec.load_initial_weights(self, path)

    def run_record(self) -> dict:
        base = {
            "args": vars(self.args),
            "case": self.case.raw,
            "variant_note": self.case.variant_note,
            "paper_form": self.case.paper_form,
            "settings": self.settings,
            "rsl_rl": self.cfg,
        }
        return self.spec.run_record(self, base)

    # evaluation ------------------------------------------------------------------------------
    def eval_context(self) -> EvalContext:
        return EvalContext(self.case, self.env.geometry, tuple(self.eval_frictions))

    def keep_best(self, evaluated: dict, iteration: int, snapshot: dict | None = None) -> None:
        """Make `evaluated` the best policy and save its networks (those of `snapshot`, else the
        current ones) as model_best.pt."""
        self.best = {"score": evaluated["score"], "iteration": iteration, "deployments": evaluated["deployments"]}
        if "selection" in evaluated:  # the figures its score stands for (a case's [selection])
            self.best["selection"] = evaluated["selection"]
        self.runner.save(str(self.rundir / "model_best.pt"), infos=self.infos(), snapshot=snapshot)

    def evaluate_current(self, frictions=None) -> dict:
        """The deterministic evaluation of the current policy, here and now: {"score", "success",
        "deadline_met", "deployments"} (and what the structure adds), the lowest score the best
        policy. With the device learner on CUDA it is one replay of a CUDA graph of the episode
        (train.ppo.device_eval), else it runs a CPU copy of the policy: a few envs stepped 300
        times, where a GPU would add a launch latency to every small step."""
        if self.device_evaluation is not None and frictions in (None, self.eval_frictions):
            return self.device_evaluation.verdict()
        return self.evaluate_policy(self.spec.policy_module(self), frictions)

    def evaluate_policy(self, policy, frictions=None) -> dict:
        """evaluate_current's verdict for a given policy module (the structure's policy_module)."""
        return self.spec.run_evaluation(self.eval_context(), policy, frictions or self.eval_frictions)

    def start_worker(self, iterations: int) -> None:
        """The per-iteration evaluations in a worker process, for a run of at least
        runner.eval_worker_iterations iterations (it costs a few seconds of CPU to start)."""
        threshold = self.settings["runner"]["eval_worker_iterations"]
        if self.is_main and threshold and iterations >= threshold and self.device_evaluation is None:
            self.hooks.worker = EvaluationWorker(self.spec, self.eval_context())
            self.hooks.late = 1

    def close_worker(self) -> None:
        if self.hooks.worker is not None:
            self.hooks.worker.close()
            self.hooks.worker = None

    def agree_on_stop(self, stop: bool) -> bool:
        """Rank 0's decision, on every rank (they must leave the loop together)."""
        if self.world == 1:
            return stop
        flag = torch.tensor([1 if stop else 0])
        torch.distributed.broadcast(flag, src=0)
        return bool(flag.item())

    # state -----------------------------------------------------------------------------------
    def infos(self) -> dict:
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
            # the last 100 episodes' returns and lengths: history.csv's mean_return goes on as if
            # the run had not stopped
            "logger_buffers": (list(self.runner.logger.rewbuffer), list(self.runner.logger.lenbuffer)),
        }

    def save_latest(self) -> None:
        self.runner.save(str(self.rundir / "checkpoint_latest.pt"), infos=self.infos())

    def restore(self, loaded: dict) -> None:
        """The whole run's state from a checkpoint (checked by load_checkpoint)."""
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
            for buffer, saved in zip(
                (self.runner.logger.rewbuffer, self.runner.logger.lenbuffer), info.get("logger_buffers", ((), ()))
            ):
                buffer.extend(float(v) for v in saved)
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

    def append_history(self, it, facts, evaluated) -> None:
        """One row per iteration in RUNDIR/history.csv (reward against episode, for plots);
        facts: the iteration's counts as TrainingHooks.submit took them."""
        path = self.rundir / "history.csv"
        d = evaluated["deployments"] if evaluated else []
        worst = max(d, key=lambda x: abs(x["t_latch_s"] - 10.0) if x["latched"] else 1e9) if d else None
        row = [
            it + 1,
            facts["episodes"],
            facts["env_steps"],
            facts["train_time_s"],
            facts["mean_return"],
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
    def progress_line(self, it, total_it, facts, episode_logs, evaluated) -> str:
        done = it + 1 - self.start_iteration
        left = (time.time() - self.resume_time) / max(done, 1) * (total_it - it - 1)
        rate = facts["env_steps"] / max(facts["train_time_s"], 1e-9)
        ret = facts["mean_return"]
        parts = [
            f"it {it + 1}/{total_it}",
            f"{rate:.3g} steps/s",
            f"return {ret:.1f}" if math.isfinite(ret) else "return -",
        ]
        latch = [e["/deploy/latch_time_s"] for e in episode_logs if "/deploy/latch_time_s" in e]
        if latch:
            succ = statistics.mean(e["/deploy/success"] for e in episode_logs)
            parts.append(f"train latch {statistics.mean(latch):.2f} s ({100 * succ:.0f}% ok)")
        if evaluated:
            d = evaluated["deployments"]
            tl = "/".join("-" if not x["latched"] else f"{x['t_latch_s']:.2f}" for x in d)
            vl = "/".join("-" if not x["latched"] else f"{x['latch_velocity_rad_s']:.3f}" for x in d)
            parts.append(f"eval {tl} s @ {vl} rad/s score {evaluated['score']:.3g}")
            if "selection" in evaluated:  # the score is the share of its draws that fail
                parts.append(f"selection {100 * evaluated['selection']['success_share']:.1f}% ok")
        parts.append(f"best {self.best['score']:.3g}@{self.best['iteration']}")
        parts.append(f"left {datetime.timedelta(seconds=int(left))}")
        if facts["friction_range_nms"]:
            low, high = facts["friction_range_nms"]
            parts.append(f"friction [{low:.5f}, {high:.5f}]")
        return " | ".join(parts)

    # the run ---------------------------------------------------------------------------------
    def run(self, iterations_total: int) -> dict:
        """Train to iterations_total and export. A SIGINT or SIGTERM, from the first evaluation
        to the export, stops at the next safe point (train.ppo.runner.Interrupted); a failure before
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
        remaining = iterations_total - self.runner.current_learning_iteration
        if remaining > 0:
            self.start_worker(remaining)  # it starts while the first evaluation runs here
        try:
            if self.is_main and self.runner.current_learning_iteration == 0 and self.initial_evaluation is None:
                self.initial_evaluation = self.evaluate_current()
                if self.spec.start_is_a_candidate(self):
                    self.keep_best(self.initial_evaluation, 0)
            if self.runner.stop_signal is not None:
                raise Interrupted(self.runner.stop_signal, "the first evaluation")
            self.start_iteration = self.runner.current_learning_iteration
            self.resume_time = time.time()
            print(
                f"{self.spec.run_label(self)}{f' per process x {self.world}' if self.world > 1 else ''} on "
                f"{self.args.device}, iterations {self.start_iteration + 1}..{iterations_total}, "
                f"run dir {self.rundir}",
                flush=True,
            )
            if remaining > 0:
                self.runner.learn(remaining)
        finally:
            self.close_worker()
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
        base = {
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
        return self.spec.summary_record(self, base)

    def export(self, out_dir: Path) -> Path:
        """The exports of the current actor (torch.export, ONNX, TorchScript) and policy.json."""
        return self.spec.export(self, out_dir)

    def finish(self) -> dict:
        if self.world == 1:
            return self.finish_main()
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
