"""What a structure gives the commands, and the training hooks' one contract.

Modules of this package import the envs, torch and the kernels where they are used: the
registry loads with every command, whose --help and flag checks answer without them, and
truss-rollout runs without torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from envs.score import deployment_score


class Structure:
    """One structure (the section, the ring): what truss-train, truss-eval, truss-rollout and
    truss-bench need of it. `args` are the command's parsed arguments."""

    name = ""

    def check_training_args(self, args) -> None:
        """truss-train: every flag of a new run checked before any work (UsageError, one line)."""
        raise NotImplementedError

    def training(self, args, run_settings: dict | None) -> Training:
        """truss-train: the training hooks of a new run or a resumed one (run_settings: its run.json)."""
        raise NotImplementedError

    def check_eval_args(self, args, frictions: list[float]) -> None:
        """truss-eval: the structure's own flags, checked before torch and Warp load (UsageError)."""

    def evaluate_command(self, args, frictions: list[float], mcap_envs: list[int]) -> None:
        """truss-eval: load the exported policy, evaluate it deterministically, report."""
        raise NotImplementedError

    def rollout_command(self, args, out: Path) -> None:
        """truss-rollout: an open-loop deployment from the CSV table, written to `out`."""
        raise NotImplementedError

    def bench(self, args, sizes: list[int] | None, device: str, steps: int) -> tuple[list[dict], list[str]]:
        """truss-bench: the timed rows and the table's lines (header row first)."""
        raise NotImplementedError


@dataclass(frozen=True)
class EvalContext:
    """What the deterministic evaluation of a run needs besides the policy: the case, the section
    geometry and the run's evaluation frictions. Picklable, with the Training spec itself: the
    trainer may run the evaluation in a worker process (train.ppo.evaluation_worker)."""

    case: object  # envs.cases.Case
    geometry: object  # kernels.geometry.SectionGeometry
    eval_frictions: tuple


class Training:
    """The hooks through which train.ppo.trainer.Trainer (`t`) trains one structure: one contract
    for every structure. policy_module gives a CPU copy of the deterministic policy (observation
    group "policy" -> the env's action); evaluate runs it as a controller (obs, t_s) -> action
    (envs.evaluate.run_episodes) and returns envs.evaluate.Deployment records; judge gives the
    verdict. evaluate and judge read the run through an EvalContext, never the trainer."""

    def default_rundir(self, t) -> Path:
        raise NotImplementedError

    def run_label(self, t) -> str:
        """What the run's first line names: its case and envs."""
        return f"case {t.case.number}{' (paper form)' if t.case.paper_form else ''}: {t.env.num_envs} envs"

    def make_env(self, t):
        raise NotImplementedError

    def rsl_rl_config(self, t) -> dict:
        raise NotImplementedError

    def initial_weights(self, t) -> None:
        """Set the fresh networks' weights where rsl-rl's initialization is not the one wanted
        (default: keep it)."""

    def load_initial_weights(self, t, path) -> None:
        raise NotImplementedError

    def start_is_a_candidate(self, t) -> bool:
        """Whether the policy the run starts from competes for the best policy (its first
        evaluation then counts as iteration 0). Default no: a fresh network's start is random."""
        return False

    def policy_module(self, t):
        """A CPU, eval-mode copy of the deterministic policy: the actor's as_jit module, what the
        exports compute (rsl-rl's MLP, the section's and the ring's actors alike)."""
        return t.runner.alg.get_policy().as_jit().cpu().eval()

    def evaluate(self, ctx: EvalContext, controller, frictions) -> list:
        raise NotImplementedError

    def run_evaluation(self, ctx: EvalContext, policy, frictions) -> dict:
        """The deterministic evaluation of a policy module at `frictions`: judge's verdict."""
        deployments = self.evaluate(ctx, lambda obs, t_s: policy(obs["policy"]), frictions)
        return self.judge(ctx, deployments)

    def evaluation_env(self, t, device: str):
        """The evaluation's env on `device`, graph-safe (auto_reset off, one env or ring per
        evaluation friction: what run_evaluation deploys), for train.ppo.device_eval; None where
        the evaluation draws anything (then it runs on the CPU). Default: None."""
        return None

    def export(self, t, out_dir: Path) -> Path:
        raise NotImplementedError

    def eval_frictions(self, t, default: list[float]) -> list[float]:
        """The frictions of the evaluation after each iteration (default: the trainer's)."""
        return default

    def run_record(self, t, base: dict) -> dict:
        """run.json: the trainer's record and what the structure adds."""
        return base

    def summary_record(self, t, base: dict) -> dict:
        """summary.json: the trainer's summary and what the structure adds."""
        return base

    def record(self, d) -> dict:
        """One deployment as summary.json and the checkpoints keep it."""
        return d.figures()

    def judge(self, ctx: EvalContext, deployments: list) -> dict:
        """The evaluation's verdict: the worst deployment's score (lower is better), success at
        every friction, the deadline met (every section within t_d +- 0.5 s) at every friction."""
        t_d = ctx.geometry.deploy_time_s
        scores = [deployment_score(d, ctx.case.cost, t_d) for d in deployments]
        deadline = all(bool(d.latched.all()) and float(np.abs(d.t_latch_s - t_d).max()) <= 0.5 for d in deployments)
        return {
            "score": max(scores),
            "success": all(d.success for d in deployments),
            "deadline_met": deadline,
            "deployments": [self.record(d) for d in deployments],
        }
