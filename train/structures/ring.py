"""The ring (kernels/ring/: N sections driven by cable motors) as a structure of the commands.

- truss-train --structure ring: PPO on the full ring, normally fine-tuning a section policy.
  Every other flag is truss-train's. The env is envs.ring_env.RingDeployEnv (the case's cost per
  section, averaged over the sections); the actor is envs.ring_env.RingSectionActor, the
  section's two-head network applied to each motor's slowest free section, and the critic
  RingCritic, the section's critic on that section, both with zero-initialized inputs for the
  rest of the ring. --init-from takes a section run's checkpoint (loaded into the section
  networks: before the first update the actor commands exactly what truss-eval --structure ring
  makes of that section policy) or a ring run's. The deterministic evaluation after each
  iteration (best-policy selection) runs one ring per evaluation friction and scores the worst
  section (envs.evaluate.deployment_score). RUNDIR holds what a section run's does;
  exported/policy.json says "structure": "ring" and lists the sections and the motor layout, and
  its policy takes the ring observation (truss-eval --structure ring --policy
  RUNDIR/exported/policy.pt). With --ring-control FILE: a whole-ring controller trained from
  scratch for one actuation design (RingControlTraining).
- truss-eval --structure ring: train/structures/ring_eval.py.
- truss-rollout --structure ring: an open-loop deployment of the full ring from a tension table.
  IN.csv has the columns t_s,tension_n: the motor tension [N] (both motors alike with the
  two-motor layout), held from each row's time to the next; the first row is at t = 0 and the
  last row's time ends the rollout. OUT.csv has t_s, then phi_<k>_rad, phidot_<k>_rad_s and
  tension_<k>_n for every section k (the cable tension arriving at the section), one row per
  control step (0.05 s). The ring's other parameters come from assets/ring.toml. --mcap streams
  the rollout (ring 0) to an MCAP file as it runs (train.mcap.logger.RingLogger: the kernels.ring
  state after every control step, rods, latch events); the CSV is the same with or without it.
- truss-bench --structure ring: section-steps per second of the batched ring kernel. One timing
  runs `steps` control steps of `num_rings` rings from a fresh state (one CUDA graph of them on
  cuda, after a warm-up that compiles, loads and captures), synchronized before the clock is
  read; the median of `repeats` timings is reported as num_rings * sections * steps / s. The
  rings start at phi0 with random per-hinge friction and a light, ring-dependent command (no
  hinge latches inside the window: a latched hinge skips work and would inflate the figure).
  With --deployment also whole deployments (bench_ring_deployment): one episode of every ring
  from the fold at 0.3 N per motor, latches included, where the steps around the last latches
  cost the most (docs/benchmarks.md); section-steps/s over the episode's steps.

The envs, torch and the kernels are imported where used (train/structures/base.py says why).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

from kernels.configfile import ConfigError
from train.cli import UsageError, atomic_write, parse_env_ids, parse_float_list, removed_on_error
from train.ppo.checkpoints import check_init_from, first_line, load_checkpoint
from train.ppo.run_config import check_run_numbers, parse_overrides, rsl_rl_config, validate_args
from train.schedule import MAX_SECTIONS, read_schedule, tension_headers
from train.structures import ring_eval
from train.structures.base import Structure, Training


def check_ring_flags(args) -> None:
    """--sections on its own (before the kernels load)."""
    if args.sections is not None and not 3 <= args.sections <= MAX_SECTIONS:
        raise UsageError(f"--sections must lie in [3, {MAX_SECTIONS}], got {args.sections}")


def ring_params(args):
    """The ring of assets/ring.toml with --sections and --motor-layout applied, checked."""
    check_ring_flags(args)
    from kernels.geometry import load_section
    from kernels.ring import MOTOR_LAYOUTS, check_design, load_ring

    if args.motor_layout is not None and args.motor_layout not in MOTOR_LAYOUTS:
        raise UsageError(f"--motor-layout must be one of {', '.join(MOTOR_LAYOUTS)}, got {args.motor_layout!r}")
    params = load_ring()
    changes = {k: v for k, v in (("sections", args.sections), ("motor_layout", args.motor_layout)) if v is not None}
    try:
        params = dataclasses.replace(params, **changes)
        check_design(params, load_section(), "--sections/--motor-layout with assets/ring.toml")
    except ConfigError as err:  # RingParams' own checks (e.g. two motors need an even ring)
        raise UsageError(f"--sections/--motor-layout: {err}") from None
    except ValueError as err:  # the design on its section (check_design names the flags)
        raise UsageError(str(err)) from None
    return params


def check_ring_control_init(path, sections: int) -> None:
    """--init-from with --ring-control: a ring-control run's checkpoint for a ring of this size."""
    actor = load_checkpoint(path, "--init-from")["actor_state_dict"]
    w = actor.get("mlp.0.weight")
    got = w.shape[1] if hasattr(w, "shape") and len(w.shape) == 2 else None
    if got != 2 * sections + 1:
        raise UsageError(
            f"--init-from: expected a ring-control run's checkpoint (an MLP on {2 * sections + 1} "
            f"inputs: every section's phi, phidot and t), got {got} inputs: {path}"
        )


# --- truss-train ----------------------------------------------------------------------------
class RingTraining(Training):
    """RingDeployEnv with the ring actor-critic; evaluation, export and summary of the ring."""

    def __init__(self, args, run_settings: dict | None = None):
        from kernels.geometry import load_section

        self.geometry = load_section()
        recorded = (run_settings or {}).get("_ring_params")  # a resumed run's own ring (run.json)
        self.params = recorded if recorded is not None else self.make_params(args)
        self.init_kind = run_settings.get("init_kind") if run_settings else None

    def make_params(self, args):
        return ring_params(args)

    def default_rundir(self, t) -> Path:
        return Path(f"runs/ring{self.params.sections}-case{t.args.case}-{datetime.datetime.now():%Y%m%d-%H%M%S}")

    def run_label(self, t) -> str:
        return f"ring of {self.params.sections} sections, case {t.case.number}: {t.env.num_envs} rings"

    def make_env(self, t):
        from envs.ring_env import RingDeployEnv

        return RingDeployEnv(
            t.case,
            t.args.num_envs,
            device=t.args.device,
            seed=t.args.seed + t.rank,
            geometry=self.geometry,
            params=self.params,
            friction_nms=t.train_friction,
            desync=True,
            episode_end=t.settings["runner"]["episode_end"],
            graph_safe=t.device_learner,
        )

    def rsl_rl_config(self, t) -> dict:
        from envs.ring_env import ring_actor_kwargs

        cfg = rsl_rl_config(t.case, t.settings, t.args.steps_per_env)
        ring_kw = ring_actor_kwargs(self.geometry, self.params)
        cfg["actor"] = {
            **cfg["actor"],
            "class_name": "envs.ring_env:RingSectionActor",
            **ring_kw,
            "actor_time": t.env.actor_time,
        }
        cfg["critic"] = {**cfg["critic"], "class_name": "envs.ring_env:RingCritic", **ring_kw}
        return cfg

    def load_initial_weights(self, t, path) -> None:
        """A section checkpoint (or a ring one) into the ring actor-critic."""
        from envs.ring_env import load_section_checkpoint

        loaded = check_init_from(path, bool(t.case.observation.get("actor_time")), "ring")
        try:
            self.init_kind = load_section_checkpoint(t.runner.alg.actor, t.runner.alg.critic, loaded)
        except (RuntimeError, KeyError, TypeError, AttributeError) as err:
            raise UsageError(
                f"--init-from: {path} does not fit this ring's actor and critic ({first_line(err)})"
            ) from None

    def run_record(self, t, base: dict) -> dict:
        return {**base, "ring": dataclasses.asdict(self.params), "init_kind": self.init_kind}

    def evaluate(self, ctx, controller, frictions) -> list:
        return ring_eval.evaluate_ring(controller, ctx.case, frictions, self.geometry, self.params, device="cpu")

    def evaluation_env(self, t, device: str):
        ctx = t.eval_context()
        return ring_eval.evaluation_env(
            ctx.case, ctx.eval_frictions, self.geometry, self.params, device, graph_safe=True
        )

    def summary_record(self, t, base: dict) -> dict:
        return {
            "structure": "ring",
            "sections": self.params.sections,
            "motor_layout": self.params.motor_layout,
            **base,
            "init_from": t.args.init_from,
            "init_kind": self.init_kind,
        }

    def export(self, t, out_dir: Path) -> Path:
        """A torch.export program, ONNX, TorchScript and policy.json of the current actor (input:
        the ring observation)."""
        from train.ppo.export import export_runner, ring_example_inputs

        n, g = self.params.sections, self.geometry
        export_runner(t.runner, out_dir, ring_example_inputs(n, t.env.actor_time))
        inputs = [name for k in range(n) for name in (f"phi_{k}_rad", f"phidot_{k}_rad_s")]
        inputs += ["t_s"] if t.env.actor_time else []
        description = {
            "structure": "ring",
            "sections": n,
            "motor_layout": self.params.motor_layout,
            "support": self.params.support,
            "inputs": inputs,
            "input_shape": [None, len(inputs)],
            "output": "a per motor",
            "output_shape": [None, t.env.num_actions],
            "tension": "T_n = tension_max_n * clip(a, 0, 1) at each motor",
            "tension_max_n": self.params.tension_max_n,
            "u_max_nm": g.u_max_nm,
            "observed_section": "each motor's slowest free section (envs.ring_env.ring_features)",
            "control_period_s": g.control_dt_s,
            "deploy_time_s": g.deploy_time_s,
            "phi0_deg": round(math.degrees(g.phi0_rad), 9),
            "case": t.case.number,
            "paper_form": t.case.paper_form,
            "cost": t.case.cost,
            "best_iteration": t.best["iteration"],
            "best_score": t.best["score"],
            "train_friction_nms": t.train_friction,
            "init_from": t.args.init_from,
            "curriculum": t.curriculum,
            "files": {"program": "policy.pt2", "onnx": "policy.onnx", "torchscript": "policy.pt"},
        }
        (out_dir / "policy.json").write_text(json.dumps(description, indent=1, default=float) + "\n")
        return out_dir


def ring_control_rsl_rl_config(case, settings: dict, control, steps_per_env=None, given_ppo=()) -> dict:
    """rsl-rl's runner config for a ring-control file: the case's, with the file's PPO settings and
    its actor and critic MLPs on the whole ring. given_ppo: the PPO keys the command line set
    (`--set ppo.KEY=...`, already in settings), which win over the file's."""
    cfg = rsl_rl_config(case, settings, steps_per_env)
    cfg["algorithm"].update({k: v for k, v in control.ppo.items() if k not in given_ppo})
    mlp = {
        "class_name": "MLPModel",
        "hidden_dims": control.hidden_dims,
        "activation": control.activation,
        "obs_normalization": True,
    }
    cfg["actor"] = {**mlp, "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": control.init_std}}
    cfg["critic"] = dict(mlp)
    return cfg


def ring_control_env(path, num_envs: int, device: str, seed: int = 0, graph_safe: bool = False):
    """The ring env of a ring-control file as its training draws it (friction, scatter, mu_p, reward),
    with the case and the file: for benches."""
    from envs.cases import load_case
    from envs.ring_control import load_ring_control
    from envs.ring_env import RingDeployEnv
    from kernels.geometry import load_section
    from kernels.ring import load_ring

    control = load_ring_control(path)
    case = load_case(3)  # the ring-control reward's case
    case.reward.update(control.case_reward)
    env = RingDeployEnv(
        case,
        num_envs,
        device=device,
        seed=seed,
        geometry=load_section(),
        params=dataclasses.replace(load_ring(), **control.design),
        friction_nms=case.friction_nms,
        desync=True,
        graph_safe=graph_safe,
        **control.env_kwargs(),
    )
    return env, case, control


class RingControlTraining(RingTraining):
    """A whole-ring controller trained from scratch for one actuation design (--ring-control FILE,
    envs.ring_control): the env draws its rings per reset and adds the ring's figures to the
    reward; the actor and critic are rsl-rl MLPs on the whole ring; the best policy is the one
    with the lowest mean deployment_score over a fixed ensemble of randomized rings."""

    def __init__(self, args, run_settings: dict | None = None):
        from envs.ring_control import ensemble_rings, load_ring_control

        recorded = (run_settings or {}).get("_ring_control")  # a resumed run's own file (run.json)
        self.control = recorded if recorded is not None else load_ring_control(args.ring_control)
        super().__init__(args, run_settings)
        c = self.control
        self.ensemble = ensemble_rings(
            c.randomization, c.eval_friction_nms, c.eval_rings_per_friction, self.params, c.eval_seed
        )

    def make_params(self, args):
        """The design of the ring-control file over assets/ring.toml (--sections still wins)."""
        from kernels.ring import check_braking

        design = {**self.control.design, **({"sections": args.sections} if args.sections is not None else {})}
        try:
            params = dataclasses.replace(ring_params(args), **design)
        except ConfigError as err:
            raise UsageError(f"--ring-control {args.ring_control}: design: {err}") from None
        check_braking(
            params,
            self.geometry,
            self.control.randomization.highest_friction_nms,
            f"{args.ring_control}: rings.friction_nms times 1 + hinge_scatter",
        )
        return params

    def eval_frictions(self, t, default: list[float]) -> list[float]:
        return self.ensemble.friction_nms

    def run_label(self, t) -> str:
        p, name = self.params, Path(t.args.ring_control).name
        return f"ring control {name} ({p.sections} sections, {p.num_motors} motors): {t.env.num_envs} rings"

    def default_rundir(self, t) -> Path:
        return Path(
            f"runs/ring{self.params.sections}-m{self.params.num_motors}-{Path(t.args.ring_control).stem}-"
            f"{datetime.datetime.now():%Y%m%d-%H%M%S}"
        )

    def make_env(self, t):
        from envs.ring_env import RingDeployEnv

        c = self.control
        t.case.reward.update(c.case_reward)
        return RingDeployEnv(
            t.case,
            t.args.num_envs,
            device=t.args.device,
            seed=t.args.seed + t.rank,
            geometry=self.geometry,
            params=self.params,
            friction_nms=t.train_friction,
            desync=True,
            episode_end=t.settings["runner"]["episode_end"],
            graph_safe=t.device_learner,
            **c.env_kwargs(),
        )

    def rsl_rl_config(self, t) -> dict:
        given = parse_overrides(t.args.set).get("ppo", {})
        return ring_control_rsl_rl_config(t.case, t.settings, self.control, t.args.steps_per_env, given)

    def initial_weights(self, t) -> None:
        """A residual over the governor starts as the governor: the actor's last layer at zero."""
        if not self.control.is_residual:
            return
        import torch

        last = [m for m in t.runner.alg.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            last.weight.zero_()
            last.bias.zero_()

    def start_is_a_candidate(self, t) -> bool:
        """A residual starts as the governor: if no update beats it, the governor is the result."""
        return self.control.is_residual

    def load_initial_weights(self, t, path) -> None:
        """A ring-control run's checkpoint of the same design (check_ring_control_init)."""
        check_ring_control_init(path, self.params.sections)
        loaded = load_checkpoint(path, "--init-from")
        try:
            t.runner.alg.actor.load_state_dict(loaded["actor_state_dict"])
            t.runner.alg.critic.load_state_dict(loaded["critic_state_dict"])
        except (RuntimeError, KeyError, TypeError, AttributeError) as err:
            raise UsageError(f"--init-from: {path} does not fit this design's controller ({first_line(err)})") from None
        self.init_kind = "ring-control"

    def run_record(self, t, base: dict) -> dict:
        return {**super().run_record(t, base), "ring_control": self.control.raw}

    def evaluate(self, ctx, controller, frictions) -> list:
        return ring_eval.evaluate_ring(
            controller,
            ctx.case,
            list(ctx.eval_frictions),
            self.geometry,
            self.params,
            device="cpu",
            hinge_friction_nms=self.ensemble.hinge_friction_nms,
            **self.controller_kwargs(),
        )

    def controller_kwargs(self) -> dict:
        """The RingDeployEnv keywords of the design's controller (its action's form, its rings' cables)."""
        c = self.control
        return {
            "nominal_tension_n": c.nominal_tension_n,
            "capstan_mu": self.ensemble.capstan_mu,
            "governor_residual_n": c.governor_residual_n,
            "governor_residual_fraction": c.governor_residual_fraction,
            "residual_outputs": c.residual_outputs,
            "governor_settings": c.governor,
        }

    def evaluation_env(self, t, device: str):
        ctx = t.eval_context()
        return ring_eval.evaluation_env(
            ctx.case,
            ctx.eval_frictions,
            self.geometry,
            self.params,
            device,
            hinge_friction_nms=self.ensemble.hinge_friction_nms,
            graph_safe=True,
            **self.controller_kwargs(),
        )

    def judge(self, ctx, deployments: list) -> dict:
        """The mean score over the ensemble; success: 95 % of its rings succeed."""
        t_d = self.geometry.deploy_time_s
        ens = ring_eval.ensemble_figures(deployments, ctx.case.cost, t_d)
        per_friction = []
        for c in sorted(set(ctx.eval_frictions)):
            group = [d for d in deployments if d.friction_nms == c]
            per_friction.append({"friction_nms": c, **ring_eval.ensemble_figures(group, ctx.case.cost, t_d)})
        deadline = all(bool(d.latched.all()) and float(abs(d.t_latch_s - t_d).max()) <= 0.5 for d in deployments)
        return {
            "score": ens["score"],
            "success": ens["success_share"] >= 0.95,
            "deadline_met": deadline,
            "ensemble": ens,
            "per_friction": per_friction,
            "deployments": [d.figures() for d in deployments[:: self.control.eval_rings_per_friction]],
        }

    def export(self, t, out_dir: Path) -> Path:
        """rsl-rl's TorchScript and ONNX exports of the MLP, and policy.json."""
        out_dir = super().export(t, out_dir)
        meta = json.loads((out_dir / "policy.json").read_text())
        c = self.control
        residual = c.is_residual
        shared = c.residual_outputs == "shared"
        a = "a" if shared else "a_m"
        if not residual:
            output = "a per motor: tension T_m = min(nominal_tension_n * exp(a_m), tension_max_n)"
        elif c.governor_residual_fraction is not None:
            output = f"T_m = clip(T_governor,m * (1 + governor_residual_fraction * clip({a}, -1, 1)), 0, tension_max_n)"
        else:
            output = f"T_m = clip(T_governor,m + governor_residual_n * {a}, 0, tension_max_n)"
        if residual:
            output = (
                f"{'one a for every motor' if shared else 'a per motor'}: tension {output} (envs.controllers.governor)"
            )
        meta.update(
            controller="mlp",
            nominal_tension_n=c.nominal_tension_n,
            governor_residual_n=c.governor_residual_n,
            governor_residual_fraction=c.governor_residual_fraction,
            residual_outputs=c.residual_outputs if residual else None,
            governor=dataclasses.asdict(c.governor) if residual else None,
            tension="see output",
            ring_params=dataclasses.asdict(self.params),
            output=output,
            observed_section="the whole ring",
            ring_control=str(Path(t.args.ring_control).resolve()),
            motors=self.params.num_motors,
        )
        (out_dir / "policy.json").write_text(json.dumps(meta, indent=1, default=float) + "\n")
        return out_dir


# --- truss-rollout --------------------------------------------------------------------------
def ring_csv_columns(num_sections: int) -> list[str]:
    n = range(num_sections)
    return ["t_s"] + [f"phi_{k}_rad" for k in n] + [f"phidot_{k}_rad_s" for k in n] + [f"tension_{k}_n" for k in n]


def write_ring_rollout_csv(path, result: dict) -> None:
    """Write ring_rollout's result: t_s, phi_<k>_rad, phidot_<k>_rad_s, tension_<k>_n."""
    phi = np.asarray(result["phi_rad"])
    table = np.column_stack(
        [np.asarray(result["t_s"]), phi, np.asarray(result["phidot_rad_s"]), np.asarray(result["tension_n"])]
    )
    with atomic_write(Path(path)) as f:
        f.write(",".join(ring_csv_columns(phi.shape[1])) + "\n")
        for row in table:
            f.write(",".join(f"{v:.9g}" for v in row) + "\n")


def rollout_ring(geometry, params, times_s, tension_n, on_step=None, **kwargs) -> dict:
    """kernels.ring.ring_rollout (kwargs: its friction_nms, phi0_rad, device, dtype), with
    `on_step(frame)` (an envs.frames.StepFrame of the ring's state) called at t = 0 and after
    every control step."""
    from envs.frames import ring_frame
    from kernels.ring import ring_rollout

    dt = geometry.control_dt_s
    on_state = None if on_step is None else (lambda k, state, control: on_step(ring_frame(k, k * dt, state, control)))
    return ring_rollout(geometry, params, times_s, tension_n, on_state=on_state, **kwargs)


# --- truss-bench ----------------------------------------------------------------------------
def _bench_rings(
    num_rings: int, sections: int, device: str, dtype, substeps: int | None = None, step_kernel: str = "serial"
):
    """The benches' rings: assets/ring.toml with `sections`, per-hinge friction uniform in 0.0005 to
    0.0015 N m s (seed 0), stepped by `step_kernel` (kernels.ring.RingModel), and what a reset to
    the fold needs. Also the generator, for the command."""
    import warp as wp

    from kernels import ring
    from kernels.geometry import load_section

    geometry = load_section()
    params = dataclasses.replace(ring.load_ring(), sections=sections)
    if substeps is not None:
        params = dataclasses.replace(params, substeps=substeps)
    rng = np.random.default_rng(0)
    friction = rng.uniform(0.0005, 0.0015, (num_rings, sections, 3))
    model = ring.make_ring_model(geometry, params, num_rings, friction, dtype=dtype, device=device)
    model.step_kernel = step_kernel
    mask = wp.ones(num_rings, dtype=wp.int32, device=device)
    phi0 = wp.full((num_rings, 1), geometry.phi0_rad, dtype=dtype, device=device)
    return model, ring.make_ring_state(model), ring.make_ring_control(model), mask, phi0, rng


def _time_from_fold(model, state, control, mask, phi0, steps: int, repeats: int, device: str) -> list[float]:
    """Wall-clock seconds of `steps` control steps from a reset to the fold, `repeats` times after
    a warm-up run (one CUDA graph of them on cuda), each synchronized before the clock is read."""
    import warp as wp

    from kernels import ring

    def run_steps():
        for _ in range(steps):
            ring.ring_step(model, state, control)

    run_steps()  # compile and load
    graph = None
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as capture:
            run_steps()
        graph = capture.graph
    times = []
    for _ in range(repeats):
        ring.ring_reset(model, state, mask, phi0)
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        if graph is not None:
            wp.capture_launch(graph)
        else:
            run_steps()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return times


def bench_ring(
    num_rings: int,
    sections: int,
    device: str = "cpu",
    steps: int = 10,
    dtype=None,
    repeats: int = 5,
    substeps: int | None = None,
    step_kernel: str = "serial",
) -> float:
    """Section-steps per second of `num_rings` rings of `sections` (the module docstring); dtype
    a Warp float type (default wp.float32)."""
    import warp as wp

    from kernels import ring

    dtype = dtype or wp.float32
    model, state, control, mask, phi0, rng = _bench_rings(num_rings, sections, device, dtype, substeps, step_kernel)
    command = rng.uniform(0.02, 0.08, (num_rings, model.params.num_motors))
    control.tension_n.assign(ring.tension_from_command(command, model.params.tension_max_n, dtype))
    times = _time_from_fold(model, state, control, mask, phi0, steps, repeats + 1, device)
    return num_rings * sections * steps / statistics.median(times[1:])


def bench_ring_deployment(
    num_rings: int,
    sections: int,
    device: str = "cpu",
    dtype=None,
    repeats: int = 3,
    tension_n: float = 0.3,
    step_kernel: str = "serial",
) -> tuple[float, float]:
    """Section-steps per second over whole deployments: one episode (geometry.episode_steps control
    steps) of `num_rings` rings of `sections` from the fold, friction as bench_ring's, every motor
    at tension_n [N]; median of `repeats`. Also the median over rings of the last latch [s] (NaN
    where a ring has not deployed)."""
    import warp as wp

    from kernels import ring
    from kernels.geometry import load_section

    dtype = dtype or wp.float32
    model, state, control, mask, phi0, _ = _bench_rings(num_rings, sections, device, dtype, step_kernel=step_kernel)
    control.tension_n.fill_(tension_n)
    steps = load_section().episode_steps
    times = _time_from_fold(model, state, control, mask, phi0, steps, repeats, device)
    latched = state.hinge_mode.numpy() == ring.MODE_LATCHED
    last = np.where(latched.all(axis=1), state.t_latch_s.numpy().max(axis=1), np.nan)
    return num_rings * sections * steps / statistics.median(times), float(np.median(last))


# --- the structure --------------------------------------------------------------------------
def refuse_selection(case) -> None:
    if case.selection.enabled:
        raise UsageError(
            "[selection] chooses a section run's best policy over mismatch draws; a ring run's is "
            "chosen at the ring's evaluation frictions (or a ring-control file's ensemble)"
        )


class RingStructure(Structure):
    name = "ring"

    def check_training_args(self, args) -> None:
        check_run_numbers(args)  # the flags alone, before the ring-control file and the kernels load
        check_ring_flags(args)
        if args.ring_control is not None and not Path(args.ring_control).is_file():
            raise UsageError(f"--ring-control file not found: {args.ring_control}")
        if args.ring_control is not None:
            from envs.ring_control import load_ring_control

            control = load_ring_control(args.ring_control)  # every key, before any work
            # the file defines the controller: its reward's case unless --case names the same one
            if args.case is None and args.case_file is None:
                args.case = control.case
            elif args.case is not None and args.case != control.case:
                raise UsageError(
                    f"--case {args.case} does not fit --ring-control {args.ring_control}: its reward is "
                    f"case {control.case}'s ([reward] case; leave --case out)"
                )
            sections = ring_params(args).sections
            refuse_selection(validate_args(args, sections)[0])
            if args.init_from is not None:
                check_ring_control_init(args.init_from, sections)
            return
        params = ring_params(args)
        case, _ = validate_args(args, params.sections)  # memory: rings of this many sections
        refuse_selection(case)
        if args.init_from is not None:
            check_init_from(args.init_from, bool(case.observation.get("actor_time")), "ring")

    def training(self, args, run_settings: dict | None) -> Training:
        if getattr(args, "ring_control", None):
            return RingControlTraining(args, run_settings)
        return RingTraining(args, run_settings)

    def check_eval_args(self, args, frictions: list[float]) -> None:
        if not 3 <= args.sections <= MAX_SECTIONS:
            raise UsageError(f"--sections must lie in [3, {MAX_SECTIONS}], got {args.sections!r}")
        if not 1 <= args.rings_per_friction <= 4096:
            raise UsageError(f"--rings-per-friction must lie in [1, 4096], got {args.rings_per_friction}")
        scale = parse_float_list(args.capstan_mu_scale, "--capstan-mu-scale")
        if len(scale) != 2:
            raise UsageError(f"--capstan-mu-scale must be LOW,HIGH, got {args.capstan_mu_scale!r}")
        args.capstan_mu_scale = scale
        from envs.limits import check_ring_draws, ring_substeps  # torch- and Warp-free
        from kernels.bounds import check_friction
        from kernels.geometry import load_section

        try:  # the integrator's bound first: it is the tighter one (ring_eval.main_ring says why)
            check_friction(frictions, load_section(), "--friction-nms", substeps=ring_substeps())
            check_ring_draws(
                (min(frictions), max(frictions)),
                args.hinge_scatter,
                scale,
                ("--friction-nms", "--hinge-scatter", "--capstan-mu-scale"),
            )
        except ValueError as err:  # ConfigError too
            raise UsageError(str(err)) from None
        if args.deploy_time_s is not None:
            ring_eval.check_deploy_time(args.deploy_time_s)

    def evaluate_command(self, args, frictions: list[float], mcap_envs: list[int]) -> None:
        ring_eval.main_ring(args, frictions, mcap_envs)

    def rollout_command(self, args, out: Path) -> None:
        from kernels.geometry import load_section
        from kernels.ring import RING_FILE, check_braking, check_design, load_ring

        if not args.tension_csv:
            raise UsageError("--tension-csv is required for --structure ring")
        geometry = load_section()
        ring_file = Path(args.ring_file or RING_FILE)
        params = load_ring(ring_file)
        if args.sections is not None:
            try:
                params = dataclasses.replace(params, sections=args.sections)
            except ConfigError as err:  # RingParams' own checks (the motors must divide the sections)
                raise UsageError(f"--sections {args.sections} with {ring_file}: {err}") from None
            try:
                check_design(params, geometry, f"--sections {args.sections} with {ring_file}")
            except ValueError as err:
                raise UsageError(str(err)) from None
        friction = params.friction_nms if args.friction_nms is None else args.friction_nms
        # the ring's hinge friction has the same unsplit RK4 step; its instability shows between 0.007 and
        # 0.01 N m s (a 6-section ring coasting after a push speeds up from 0.38 to 4.2 rad/s at 0.01), so
        # the section's bound (0.0056) keeps the ring inside its stable range too
        check_braking(params, geometry, friction, "--friction-nms")
        times, tension = read_schedule(
            args.tension_csv,
            tension_headers(params.num_motors),
            (params.tension_max_n, f"tension_max_n in {ring_file}"),
        )
        phi0 = None if args.phi0_deg is None else math.radians(args.phi0_deg)
        if phi0 is not None:
            from kernels.ring import check_phi0

            try:
                check_phi0(params, geometry, phi0, f"--phi0-deg (with {ring_file} hinges.phi_min_deg)")
            except ValueError as err:
                raise UsageError(str(err)) from None
        logger = None
        if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
            from kernels.ring import tension_per_step
            from train.mcap.logger import RingLogger

            mcap_envs = parse_env_ids(args.mcap_envs, 1, what="a rollout has env 0 only")
            # what ring_rollout would refuse is refused before the file exists: no partial log
            tension_per_step(times, tension, geometry.control_dt_s, params.tension_max_n, params.num_motors)
            logger = RingLogger(
                args.mcap,
                geometry,
                params,
                mcap_envs,
                [friction],
                {
                    "command": "truss-rollout --structure ring",
                    "tension_csv": str(args.tension_csv),
                    "ring_file": str(ring_file),
                    "phi0_rad": geometry.phi0_rad if phi0 is None else phi0,
                    "seed": "none (open loop)",
                },
                num_envs=1,
                sim_dtype="float64",
                sim_device=args.device,
            )
        with removed_on_error(args.mcap):
            try:
                result = rollout_ring(
                    geometry,
                    params,
                    times,
                    tension,
                    friction_nms=args.friction_nms,
                    phi0_rad=phi0,
                    device=args.device,
                    on_step=logger.on_step if logger else None,
                )
            finally:
                if logger:
                    logger.close()
        write_ring_rollout_csv(out, result)
        latched = np.isfinite(result["t_latch_s"])
        if latched.all():
            print(
                f"all {params.sections} sections latched, the last at t = {np.max(result['t_latch_s']):.4f} s "
                f"(fastest latch {np.max(np.abs(result['phidot_latch_rad_s'])):.4f} rad/s); wrote {out}"
            )
        else:
            print(
                f"{int(latched.sum())} of {params.sections} sections latched by t = {result['t_s'][-1]:.2f} s; "
                f"wrote {out}"
            )
        if args.mcap:
            print(f"mcap: {args.mcap}")

    def bench(self, args, sizes, device: str, steps: int) -> tuple[list[dict], list[str]]:
        rows = []
        deployment = getattr(args, "deployment", False)
        for n in sizes or [4096, 65536]:
            for kernel in args.ring_kernels:
                rate = bench_ring(n, args.sections, device, steps, repeats=args.repeats, step_kernel=kernel)
                row = {"rings": n, "sections": args.sections, "kernel": kernel, "section_steps_per_s": rate}
                if deployment:
                    whole, last = bench_ring_deployment(
                        n, args.sections, device, repeats=args.repeats, step_kernel=kernel
                    )
                    row |= {"deployment_section_steps_per_s": whole, "deployment_last_latch_s": last}
                rows.append(row)
                print(f"  {n} rings, {kernel} kernel done", flush=True)
        head = f"{'rings':>10} {'sections':>9} {'kernel':>7} {'section-steps/s':>16}"
        lines = [head + (f" {'whole deployment':>17} {'last latch s':>13}" if deployment else "")]
        for r in rows:
            line = f"{r['rings']:>10} {r['sections']:>9} {r['kernel']:>7} {r['section_steps_per_s']:>16.3e}"
            if deployment:
                line += f" {r['deployment_section_steps_per_s']:>17.3e} {r['deployment_last_latch_s']:>13.2f}"
            lines.append(line)
        return rows, lines


RING = RingStructure()
