"""truss-train --structure ring: PPO on the full ring, normally fine-tuning a section policy.

    truss-train --structure ring --case 3 --num-envs 512 [--sections 24] [--motor-layout one|two]
                [--init-from SECTION_RUNDIR/model_best.pt] [--iterations I] [--out RUNDIR] ...

Every other flag is truss-train's. The env is envs.ring_env.RingDeployEnv (the case's cost per
section, averaged over the sections); the actor is envs.ring_env.RingSectionActor, the section's
two-head network applied to each motor's slowest free section, and the critic RingCritic, the
section's critic on that section, both with zero-initialized inputs for the rest of the ring.
--init-from takes a section run's checkpoint (loaded into the section networks: before the first
update the actor commands exactly what truss-eval --structure ring makes of that section policy)
or a ring run's. The deterministic evaluation after each iteration (best-policy selection) runs
one ring per evaluation friction and scores the worst section (train.evaluate_ring.ring_score).
RUNDIR holds what a section run's does; exported/policy.json says "structure": "ring" and lists
the sections and the motor layout, and its policy takes the ring observation (truss-eval
--structure ring --policy RUNDIR/exported/policy.pt).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
from pathlib import Path

from kernels.configfile import ConfigError
from train.cli import UsageError
from train.train import Trainer, check_init_from, resume, rsl_rl_config, start, validate_args


def wants_ring(args) -> bool:
    """Whether truss-train runs the ring: --structure ring, or --resume of a ring run."""
    structure = getattr(args, "structure", "section")
    if structure not in ("section", "ring"):
        raise UsageError(f"--structure must be section or ring, got {structure!r}")
    if args.resume is not None:
        from train.train import read_run_record

        return read_run_record(args.resume)["args"].get("structure") == "ring"
    if structure == "section":
        for flag in ("sections", "motor_layout"):
            if getattr(args, flag, None) is not None:
                raise UsageError(f"--{flag.replace('_', '-')} applies to --structure ring only")
    return structure == "ring"


def ring_params(args):
    """The ring of assets/ring.toml with --sections and --motor-layout applied, checked."""
    from kernels.ring import MOTOR_LAYOUTS, load_ring

    params = load_ring()
    from train.rollout import MAX_SECTIONS

    if args.sections is not None and not 3 <= args.sections <= MAX_SECTIONS:
        raise UsageError(f"--sections must lie in [3, {MAX_SECTIONS}], got {args.sections}")
    if args.motor_layout is not None and args.motor_layout not in MOTOR_LAYOUTS:
        raise UsageError(f"--motor-layout must be one of {', '.join(MOTOR_LAYOUTS)}, got {args.motor_layout!r}")
    changes = {k: v for k, v in (("sections", args.sections), ("motor_layout", args.motor_layout)) if v is not None}
    try:
        return dataclasses.replace(params, **changes)
    except ConfigError as err:  # RingParams' own checks (e.g. two motors need an even ring)
        raise UsageError(f"--sections/--motor-layout: {err}") from None


class RingTrainer(Trainer):
    """Trainer on RingDeployEnv with the ring actor-critic; evaluation, export and summary of the ring."""

    def __init__(self, args, run_settings: dict | None = None, **kwargs):
        from kernels.geometry import load_section

        self.geometry = load_section()
        self.params = self.make_params(args)
        self.init_kind = run_settings.get("init_kind") if run_settings else None
        super().__init__(args, run_settings, **kwargs)

    def make_params(self, args):
        return ring_params(args)

    def default_rundir(self) -> Path:
        return Path(f"runs/ring{self.params.sections}-case{self.args.case}-{datetime.datetime.now():%Y%m%d-%H%M%S}")

    def make_env(self):
        from envs.ring_env import RingDeployEnv

        return RingDeployEnv(
            self.case,
            self.args.num_envs,
            device=self.args.device,
            seed=self.args.seed + self.rank,
            geometry=self.geometry,
            params=self.params,
            friction_nms=self.train_friction,
            desync=True,
        )

    def make_rsl_rl_config(self) -> dict:
        from envs.ring_env import ring_actor_kwargs

        cfg = rsl_rl_config(self.case, self.settings, self.args.steps_per_env)
        ring_kw = ring_actor_kwargs(self.geometry, self.params)
        cfg["actor"] = {
            **cfg["actor"],
            "class_name": "envs.ring_env:RingSectionActor",
            **ring_kw,
            "actor_time": self.env.actor_time,
        }
        cfg["critic"] = {**cfg["critic"], "class_name": "envs.ring_env:RingCritic", **ring_kw}
        return cfg

    def load_initial_weights(self, path) -> None:
        """A section checkpoint (or a ring one) into the ring actor-critic."""
        from envs.ring_env import load_section_checkpoint
        from train.train import first_line

        loaded = check_init_from(path, bool(self.case.observation.get("actor_time")), "ring")
        try:
            self.init_kind = load_section_checkpoint(self.runner.alg.actor, self.runner.alg.critic, loaded)
        except (RuntimeError, KeyError, TypeError, AttributeError) as err:
            raise UsageError(
                f"--init-from: {path} does not fit this ring's actor and critic ({first_line(err)})"
            ) from None

    def run_record(self) -> dict:
        return {**super().run_record(), "ring": dataclasses.asdict(self.params), "init_kind": self.init_kind}

    # evaluation ------------------------------------------------------------------------------
    def policy_fn(self):
        """The deterministic ring command (the exports' output) of a CPU copy of the actor."""
        from envs.ring_env import RingPolicyExport

        policy = RingPolicyExport(self.runner.alg.get_policy()).cpu().eval()
        return lambda obs, t_s: policy(obs["policy"].cpu())

    def evaluate_current(self, frictions=None) -> dict:
        from train.evaluate_ring import evaluate_ring, ring_score

        deployments = evaluate_ring(
            self.policy_fn(), self.case, frictions or self.eval_frictions, self.geometry, self.params, device="cpu"
        )
        t_d = self.geometry.deploy_time_s
        scores = [ring_score(d, self.case.cost, t_d) for d in deployments]
        deadline = all(bool(d.latched.all()) and float(abs(d.t_latch_s - t_d).max()) <= 0.5 for d in deployments)
        return {
            "score": max(scores),
            "success": all(d.success for d in deployments),
            "deadline_met": deadline,
            "deployments": [d.figures() for d in deployments],
        }

    # the end ---------------------------------------------------------------------------------
    def summary_record(self) -> dict:
        return {
            "structure": "ring",
            "sections": self.params.sections,
            "motor_layout": self.params.motor_layout,
            **super().summary_record(),
            "init_from": self.args.init_from,
            "init_kind": self.init_kind,
        }

    def export(self, out_dir: Path) -> Path:
        """A torch.export program, ONNX, TorchScript and policy.json of the current actor (input:
        the ring observation)."""
        from train.export import export_runner, ring_example_inputs

        n, g = self.params.sections, self.geometry
        export_runner(self.runner, out_dir, ring_example_inputs(n, self.env.actor_time))
        inputs = [name for k in range(n) for name in (f"phi_{k}_rad", f"phidot_{k}_rad_s")]
        inputs += ["t_s"] if self.env.actor_time else []
        description = {
            "structure": "ring",
            "sections": n,
            "motor_layout": self.params.motor_layout,
            "support": self.params.support,
            "inputs": inputs,
            "input_shape": [None, len(inputs)],
            "output": "a per motor",
            "output_shape": [None, self.params.num_motors],
            "tension": "T_n = tension_max_n * clip(a, 0, 1) at each motor",
            "tension_max_n": self.params.tension_max_n,
            "u_max_nm": g.u_max_nm,
            "observed_section": "each motor's slowest free section (envs.ring_env.ring_features)",
            "control_period_s": g.control_dt_s,
            "deploy_time_s": g.deploy_time_s,
            "phi0_deg": round(math.degrees(g.phi0_rad), 9),
            "case": self.case.number,
            "paper_form": self.case.paper_form,
            "cost": self.case.cost,
            "best_iteration": self.best["iteration"],
            "best_score": self.best["score"],
            "train_friction_nms": self.train_friction,
            "init_from": self.args.init_from,
            "curriculum": self.curriculum,
            "files": {"program": "policy.pt2", "onnx": "policy.onnx", "torchscript": "policy.pt"},
        }
        (out_dir / "policy.json").write_text(json.dumps(description, indent=1, default=float) + "\n")
        return out_dir


def check_ring_control_init(path, sections: int) -> None:
    """--init-from with --ring-control: a ring-control run's checkpoint for a ring of this size."""
    from train.train import load_checkpoint

    actor = load_checkpoint(path, "--init-from")["actor_state_dict"]
    w = actor.get("mlp.0.weight")
    got = w.shape[1] if hasattr(w, "shape") and len(w.shape) == 2 else None
    if got != 2 * sections + 1:
        raise UsageError(
            f"--init-from: expected a ring-control run's checkpoint (an MLP on {2 * sections + 1} "
            f"inputs: every section's phi, phidot and t), got {got} inputs: {path}"
        )


class RingControlTrainer(RingTrainer):
    """A whole-ring controller trained from scratch for one actuation design (--ring-control FILE,
    envs.ring_control): the env draws its rings per reset and adds the ring's figures to the
    reward; the actor and critic are rsl-rl MLPs on the whole ring; the best policy is the one
    with the lowest mean ring_score over a fixed ensemble of randomized rings."""

    def __init__(self, args, run_settings: dict | None = None, **kwargs):
        from envs.ring_control import ensemble_rings, load_ring_control

        self.control = load_ring_control(args.ring_control)
        super().__init__(args, run_settings, **kwargs)
        c = self.control
        self.ensemble = ensemble_rings(
            c.randomization, c.eval_friction_nms, c.eval_rings_per_friction, self.params, c.eval_seed
        )
        self.eval_frictions = self.ensemble.friction_nms

    def make_params(self, args):
        """The design of the ring-control file over assets/ring.toml (--sections still wins)."""
        from kernels import section

        design = {**self.control.design, **({"sections": args.sections} if args.sections is not None else {})}
        try:
            params = dataclasses.replace(ring_params(args), **design)
        except ConfigError as err:
            raise UsageError(f"--ring-control {args.ring_control}: design: {err}") from None
        section.check_friction(
            self.control.randomization.highest_friction_nms,
            self.geometry,
            f"{args.ring_control}: rings.friction_nms times 1 + hinge_scatter",
            substeps=params.substeps,
        )
        return params

    def default_rundir(self) -> Path:
        return Path(
            f"runs/ring{self.params.sections}-m{self.params.num_motors}-{Path(self.args.ring_control).stem}-"
            f"{datetime.datetime.now():%Y%m%d-%H%M%S}"
        )

    def make_env(self):
        from envs.ring_env import RingDeployEnv

        c = self.control
        self.case.reward.update(c.case_reward)
        return RingDeployEnv(
            self.case,
            self.args.num_envs,
            device=self.args.device,
            seed=self.args.seed + self.rank,
            geometry=self.geometry,
            params=self.params,
            friction_nms=self.train_friction,
            desync=True,
            randomization=c.randomization,
            ring_reward=c.reward,
            nominal_tension_n=c.nominal_tension_n,
            unlatched_velocity_rad_s=c.unlatched_velocity_rad_s,
        )

    def make_rsl_rl_config(self) -> dict:
        c = self.control
        cfg = rsl_rl_config(self.case, self.settings, self.args.steps_per_env)
        cfg["algorithm"].update(c.ppo)
        mlp = {
            "class_name": "MLPModel",
            "hidden_dims": c.hidden_dims,
            "activation": c.activation,
            "obs_normalization": True,
        }
        cfg["actor"] = {**mlp, "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": c.init_std}}
        cfg["critic"] = dict(mlp)
        return cfg

    def load_initial_weights(self, path) -> None:
        """A ring-control run's checkpoint of the same design (check_ring_control_init)."""
        from train.train import first_line, load_checkpoint

        check_ring_control_init(path, self.params.sections)
        loaded = load_checkpoint(path, "--init-from")
        try:
            self.runner.alg.actor.load_state_dict(loaded["actor_state_dict"])
            self.runner.alg.critic.load_state_dict(loaded["critic_state_dict"])
        except (RuntimeError, KeyError, TypeError, AttributeError) as err:
            raise UsageError(f"--init-from: {path} does not fit this design's controller ({first_line(err)})") from None
        self.init_kind = "ring-control"

    def run_record(self) -> dict:
        return {**super().run_record(), "ring_control": self.control.raw}

    def policy_fn(self):
        policy = self.runner.alg.get_policy().as_jit().cpu().eval()  # the exported module, a copy
        return lambda obs, t_s: policy(obs["policy"].cpu())

    def evaluate_current(self, frictions=None) -> dict:
        from train.evaluate_ring import ensemble_figures, evaluate_ring

        deployments = evaluate_ring(
            self.policy_fn(),
            self.case,
            self.eval_frictions,
            self.geometry,
            self.params,
            device="cpu",
            hinge_friction_nms=self.ensemble.hinge_friction_nms,
            nominal_tension_n=self.control.nominal_tension_n,
            capstan_mu=self.ensemble.capstan_mu,
        )
        t_d = self.geometry.deploy_time_s
        ens = ensemble_figures(deployments, self.case.cost, t_d)
        per_friction = []
        for c in sorted(set(self.eval_frictions)):
            group = [d for d in deployments if d.friction_nms == c]
            per_friction.append({"friction_nms": c, **ensemble_figures(group, self.case.cost, t_d)})
        deadline = all(bool(d.latched.all()) and float(abs(d.t_latch_s - t_d).max()) <= 0.5 for d in deployments)
        return {
            "score": ens["score"],
            "success": ens["success_share"] >= 0.95,
            "deadline_met": deadline,
            "ensemble": ens,
            "per_friction": per_friction,
            "deployments": [d.figures() for d in deployments[:: self.control.eval_rings_per_friction]],
        }

    def export(self, out_dir: Path) -> Path:
        """rsl-rl's TorchScript and ONNX exports of the MLP, and policy.json."""
        out_dir = super().export(out_dir)
        meta = json.loads((out_dir / "policy.json").read_text())
        meta.update(
            controller="mlp",
            nominal_tension_n=self.control.nominal_tension_n,
            tension="see output",
            ring_params=dataclasses.asdict(self.params),
            output="a per motor: tension T_m = min(nominal_tension_n * exp(a_m), tension_max_n)",
            observed_section="the whole ring",
            ring_control=str(Path(self.args.ring_control).resolve()),
            motors=self.params.num_motors,
        )
        (out_dir / "policy.json").write_text(json.dumps(meta, indent=1, default=float) + "\n")
        return out_dir


def main_ring(args, given=frozenset()):
    """truss-train's ring branch: check everything, then train (or resume a ring run)."""
    from train.train import read_run_record

    if args.resume is not None:
        control = read_run_record(args.resume)["args"].get("ring_control")
        return resume(RingControlTrainer if control else RingTrainer, args, given or {"resume"})
    if args.ring_control is not None:
        from envs.ring_control import load_ring_control

        load_ring_control(args.ring_control)  # every key, before any work
        sections = ring_params(args).sections
        validate_args(args, sections)
        if args.init_from is not None:
            check_ring_control_init(args.init_from, sections)
        return start(RingControlTrainer, args)
    params = ring_params(args)
    case, _ = validate_args(args, params.sections)  # memory: rings of this many sections
    if args.init_from is not None:
        check_init_from(args.init_from, bool(case.observation.get("actor_time")), "ring")
    return start(RingTrainer, args)
