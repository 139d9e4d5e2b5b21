"""The section (one Warp section per env, kernels/section.py) as a structure of the commands.

- truss-train: envs.section_env.SectionDeployEnv and the paper's actor-critic (envs.actor); the
  deterministic evaluation after each iteration runs one env per evaluation friction.
- truss-eval: an exported section policy at each friction (latch time, latch velocity, peak
  torque, control energy); --plots, --json, --mcap.
- truss-rollout: one section open loop from a t_s,torque_nm table (float64).
- truss-bench: env-steps/s of the Warp kernel beside the same equations in eager torch.

The envs, torch and the kernels are imported where used (train/structures/base.py says why).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from kernels.configfile import ConfigError
from kernels.geometry import sample_per_step
from train.cli import UsageError, atomic_write, removed_on_error
from train.policy_io import check_section_inputs, file_sha256, load_policy, policy_case, probe_policy
from train.ppo.checkpoints import check_init_from, first_line
from train.ppo.run_config import rsl_rl_config, validate_args
from train.schedule import read_schedule, write_csv
from train.structures.base import Structure, Training

DEFAULT_BENCH_SIZES = {"cuda": [4096, 65536, 1 << 20, 1 << 24], "cpu": [4096, 65536, 1 << 20]}


def controller(module):
    """A section policy module (observation -> a) as a controller (obs, t_s) -> a."""
    return lambda obs, t_s: module(obs["policy"])


def record(d) -> dict:
    """One section deployment (envs.evaluate.Deployment, one section) as truss-eval's JSON and
    summary.json keep it."""
    return {
        "friction_nms": d.friction_nms,
        "latched": bool(d.latched.all()),
        "t_latch_s": float(d.t_latch_s[0]),
        "latch_velocity_rad_s": float(d.latch_velocity_rad_s[0]),
        "peak_torque_nm": float(d.command.max()),
        "control_energy_j": d.actuator_work_j,
        "episode_return": d.episode_return,
        "success": d.success,
    }


# --- truss-train ----------------------------------------------------------------------------
class SectionTraining(Training):
    """PPO on the section env with the paper's actor-critic."""

    def default_rundir(self, t) -> Path:
        return Path(f"runs/case{t.args.case}-{datetime.datetime.now():%Y%m%d-%H%M%S}")

    def make_env(self, t):
        from envs.section_env import SectionDeployEnv

        return SectionDeployEnv(
            t.case,
            t.args.num_envs,
            device=t.args.device,
            seed=t.args.seed + t.rank,
            friction_nms=t.train_friction,
            desync=True,
            critic_friction=t.curriculum is not None and t.settings["curriculum"]["critic_friction"],
            episode_end=t.settings["runner"]["episode_end"],
            graph_safe=t.device_learner,
        )

    def rsl_rl_config(self, t) -> dict:
        return rsl_rl_config(t.case, t.settings, t.args.steps_per_env)

    def load_initial_weights(self, t, path) -> None:
        loaded = check_init_from(
            path, bool(t.case.observation.get("actor_time")), "section", residual=t.case.tracking.enabled
        )
        try:
            t.runner.alg.actor.load_state_dict(loaded["actor_state_dict"])
            t.runner.alg.critic.load_state_dict(loaded["critic_state_dict"])
        except (RuntimeError, KeyError, TypeError, AttributeError) as err:
            raise UsageError(
                f"--init-from: {path} does not fit this case's actor and critic ({first_line(err)})"
            ) from None

    def evaluate(self, ctx, controller, frictions) -> list:
        from envs.evaluate import evaluate

        return evaluate(controller, ctx.case, frictions, device="cpu", geometry=ctx.geometry)

    def evaluation_env(self, t, device: str):
        """envs.evaluate's env, where it draws nothing: no [selection], no mismatch but a
        friction range (which the evaluation replaces by its frictions)."""
        from envs.evaluate import evaluation_env

        ctx = t.eval_context()
        if ctx.case.selection.enabled:
            return None
        env = evaluation_env(ctx.case, ctx.eval_frictions, device, ctx.geometry, graph_safe=True)
        return env if env.draws is None else None

    def run_evaluation(self, ctx, policy, frictions) -> dict:
        """The deployments at the evaluation's frictions; with the case's [selection] table the
        score that chooses the best policy is its draws' (train.robustness.selection_verdict)."""
        verdict = super().run_evaluation(ctx, policy, frictions)
        if ctx.case.selection.enabled:
            from train.robustness import selection_verdict

            verdict.update(selection_verdict(policy, ctx.case, ctx.geometry))
        return verdict

    def record(self, d) -> dict:
        return record(d)

    def export(self, t, out_dir: Path) -> Path:
        from train.ppo.export import export_policy

        return export_policy(
            t.runner,
            out_dir,
            t.case,
            t.env.geometry,
            extra={
                "best_iteration": t.best["iteration"],
                "best_score": t.best["score"],
                "train_friction_nms": t.train_friction,
                "curriculum": t.curriculum,
            },
        )


# --- truss-rollout --------------------------------------------------------------------------
def rollout_section(
    torque_nm_per_step,
    friction_nms: float,
    phi0_rad: float | None = None,
    device: str = "cpu",
    dtype=None,
    geometry=None,
    on_step=None,
) -> dict:
    """Run one section open loop (kernels.section.section_rollout); one torque per control step [N m].

    `on_step(frame)` (an envs.frames.StepFrame, arrays over the one env, no reward) is called at
    t = 0 (k = 0, torque 0) and after every control step k = 1..n, as the run goes: a logger that
    writes as it is called keeps everything up to an interruption.

    Returns {t_s, phi_rad, phidot_rad_s, latched} with one entry per control step boundary
    (len = steps + 1, from t = 0), and t_latch_s, phidot_latch_rad_s (None if it never latched).
    """
    from envs.frames import StepFrame
    from kernels.geometry import load_section
    from kernels.section import section_rollout

    geometry = geometry or load_section()
    dt = geometry.control_dt_s

    def on_state(k, state, control):
        on_step(
            StepFrame(
                k,
                k * dt,
                state.phi_rad.numpy()[:1].astype(np.float64),
                state.phidot_rad_s.numpy()[:1].astype(np.float64),
                state.latched.numpy()[:1] != 0,
                torque_nm=control.torque_nm.numpy()[:1].astype(np.float64),
            )
        )

    return section_rollout(
        torque_nm_per_step,
        friction_nms,
        phi0_rad,
        device=device,
        dtype=dtype,
        geometry=geometry,
        on_state=on_state if on_step else None,
    )


# --- truss-bench ----------------------------------------------------------------------------
def torch_section_step(phi, phidot, latched, torque, friction, g, substeps):
    """The section's equations in eager torch (the baseline): RK4 substeps, latch at phi_d."""
    import torch

    a, h = g.horizontal_half_m, g.height_m
    k_diag = g.diagonal_half_m**2 - h**2 / 4 - a**2
    mh, md, mv = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg

    def accel(x, v):
        s, c = torch.sin(0.5 * x), torch.cos(0.5 * x)
        w, w1, w2 = 2 * a * s, a * c, -0.5 * a * s
        g2 = k_diag + a * a * c * c
        d = torch.sqrt(w * w + h * h)
        m = (
            (2 * mh / 3) * (0.5 * a * a + 1.5 * w1 * w1)
            + mv * w1 * w1
            + (md / 3) * (2 * w1 * w1 + w * w * w1 * w1 / (8 * g2))
        )
        q1 = (2 * w * w1**3 + 2 * w * w * w1 * w2) / g2 + w**3 * w1**3 / (2 * g2 * g2)
        dm = 2 * mh * w1 * w2 + 2 * mv * w1 * w2 + (md / 3) * (4 * w1 * w2 + q1 / 8)
        dpsi = w * w1 / (d * torch.sqrt(g2))
        q = torque * (2 + dpsi) - friction * (2 + dpsi * dpsi) * v
        return (q - 0.5 * dm * v * v) / m

    dt = g.control_dt_s / substeps
    free = latched == 0
    for _ in range(substeps):
        k1v = accel(phi, phidot)
        k2x = phidot + 0.5 * dt * k1v
        k2v = accel(phi + 0.5 * dt * phidot, k2x)
        k3x = phidot + 0.5 * dt * k2v
        k3v = accel(phi + 0.5 * dt * k2x, k3x)
        k4x = phidot + dt * k3v
        k4v = accel(phi + dt * k3x, k4x)
        phi_n = phi + dt / 6 * (phidot + 2 * k2x + 2 * k3x + k4x)
        phidot_n = phidot + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        hit = free & (phi_n >= g.phi_latch_rad)
        phi = torch.where(free, torch.where(hit, torch.full_like(phi, g.phi_latch_rad), phi_n), phi)
        phidot = torch.where(free & ~hit, phidot_n, torch.where(hit, torch.zeros_like(phidot), phidot))
        latched = torch.where(hit, torch.ones_like(latched), latched)
        free = free & ~hit
    return phi, phidot, latched


def sync(device):
    import torch
    import warp as wp

    wp.synchronize_device(device)
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def bench_warp_section(n, device, steps, repeats, geometry):
    import warp as wp

    from kernels import section

    rng = np.random.default_rng(0)
    model = section.make_model(geometry, n, rng.uniform(0.0005, 0.0015, n), device=device)
    control = section.make_control(model)
    control.torque_nm.fill_(0.05 * geometry.u_max_nm)
    state = section.make_state(model)
    phi0 = wp.clone(state.phi_rad)

    def fresh():
        wp.copy(state.phi_rad, phi0)
        for arr in (state.phidot_rad_s, state.latched, state.step_count):
            arr.zero_()

    def run_steps():
        for _ in range(steps):
            section.step(model, state, control)

    graph = None
    run_steps()  # compile and load
    if device.startswith("cuda"):
        with wp.ScopedCapture(device=device) as capture:
            run_steps()
        graph = capture.graph
    times = []
    for _ in range(repeats + 1):
        fresh()
        sync(device)
        t0 = time.perf_counter()
        if graph is not None:
            wp.capture_launch(graph)
        else:
            run_steps()
        sync(device)
        times.append(time.perf_counter() - t0)
    latched = int(state.latched.numpy().sum())
    return n * steps / statistics.median(times[1:]), latched


def bench_torch_section(n, device, steps, repeats, geometry):
    import torch

    gen = torch.Generator().manual_seed(0)
    friction = (torch.rand(n, generator=gen, dtype=torch.float32) * 0.001 + 0.0005).to(device)
    torque = torch.full((n,), 0.05 * geometry.u_max_nm, device=device)
    times, latched = [], None
    with torch.no_grad():
        for _ in range(repeats + 1):
            phi = torch.full((n,), geometry.phi0_rad, device=device)
            phidot = torch.zeros(n, device=device)
            latched = torch.zeros(n, dtype=torch.int32, device=device)
            sync(device)
            t0 = time.perf_counter()
            for _ in range(steps):
                phi, phidot, latched = torch_section_step(
                    phi, phidot, latched, torque, friction, geometry, geometry.substeps
                )
            sync(device)
            times.append(time.perf_counter() - t0)
    return n * steps / statistics.median(times[1:]), int(latched.sum())


# --- the structure --------------------------------------------------------------------------
class SectionStructure(Structure):
    name = "section"

    def check_training_args(self, args) -> None:
        for flag in ("sections", "motor_layout", "ring_control"):
            if getattr(args, flag, None) is not None:
                raise UsageError(f"--{flag.replace('_', '-')} applies to --structure ring only")
        case, _ = validate_args(args)
        if args.init_from is not None:
            check_init_from(
                args.init_from, bool(case.observation.get("actor_time")), "section", residual=case.tracking.enabled
            )

    def training(self, args, run_settings: dict | None) -> Training:
        return SectionTraining()

    def check_eval_args(self, args, frictions: list[float]) -> None:
        from kernels.bounds import check_friction
        from kernels.geometry import load_section

        try:
            check_friction(frictions, load_section(), "--friction-nms")
        except ValueError as err:
            raise UsageError(str(err)) from None

    def evaluate_command(self, args, frictions: list[float], mcap_envs: list[int]) -> None:
        from envs.evaluate import evaluate
        from envs.mismatch import check_friction_draws
        from kernels.geometry import load_section

        policy, meta = load_policy(args.policy, args.device)
        check_section_inputs(meta, str(Path(args.policy).with_name("policy.json")))
        probe_policy(policy, len(meta["inputs"]), 1, args.policy)
        case = policy_case(meta, Path(args.policy).with_name("policy.json"), note=lambda m: print(m, file=sys.stderr))
        check_friction_draws(  # the evaluation runs at the frictions given, with the case's hinge factors
            dataclasses.replace(case.mismatch, friction_nms=None),
            frictions,
            f"--friction-nms with {case.source}'s [mismatch]",
        )
        logger = None
        if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
            from envs.section_env import warp_device
            from train.mcap.logger import SectionLogger

            logger = SectionLogger(
                args.mcap,
                load_section(),
                mcap_envs,
                frictions,
                {
                    "command": "truss-eval",
                    "case_number": case.number,
                    "paper_form": case.paper_form,
                    "seed": 0,
                    "case": {k: v for k, v in case.raw.items()},
                    "policy": {
                        "path": str(args.policy),
                        "sha256": file_sha256(args.policy),
                        "policy.json": json.dumps(meta),
                    },
                },
                sim_dtype="float32",
                sim_device=warp_device(args.device),
            )
        with removed_on_error(args.mcap):
            try:
                deployments = evaluate(
                    controller(policy),
                    case,
                    frictions,
                    device=args.device,
                    on_step=logger.on_step if logger else None,
                )
            finally:
                if logger:
                    logger.close()
        print(f"policy {args.policy} (case {case.number}{', paper form' if case.paper_form else ''})")
        print(
            f"{'friction N m s':>15} {'latch s':>8} {'v_latch rad/s':>14} {'peak torque N m':>16} "
            f"{'energy J':>10} {'success':>8}"
        )
        for r in map(record, deployments):
            print(
                f"{r['friction_nms']:>15.5f} {r['t_latch_s']:>8.3f} {r['latch_velocity_rad_s']:>14.4f} "
                f"{r['peak_torque_nm']:>16.3e} {r['control_energy_j']:>10.3e} {'yes' if r['success'] else 'no':>8}"
            )
        if args.json:
            with atomic_write(args.json) as f:
                json.dump(
                    {
                        "policy": str(args.policy),
                        "policy_sha256": file_sha256(args.policy),
                        "case": case.number,
                        "deployments": [record(d) for d in deployments],
                    },
                    f,
                    indent=1,
                    default=float,
                )
        if args.plots:
            from train.plots import plot_section_deployments, plot_training_history

            written = plot_section_deployments(deployments, Path(args.plots), case)
            history = Path(args.policy).resolve().parent.parent / "history.csv"
            if history.is_file():
                try:
                    written.append(plot_training_history(history, Path(args.plots)))
                except ConfigError as err:  # the evaluation stands; the run's log is what is damaged
                    print(f"note: no reward plot: {err}", file=sys.stderr)
            print("plots: " + ", ".join(str(p) for p in written))
        if args.mcap:
            print(f"mcap: {args.mcap}")

    def rollout_command(self, args, out: Path) -> None:
        from kernels import section
        from kernels.geometry import load_section

        if not args.torque_csv:
            raise UsageError("--torque-csv is required for --structure section")
        geometry = load_section()
        friction = 0.001 if args.friction_nms is None else args.friction_nms
        section.check_friction(friction, geometry, "--friction-nms")
        times, torque = read_schedule(
            args.torque_csv,
            ("t_s", "torque_nm"),
            (section.max_torque_nm(geometry), f"{section.MAX_TORQUE_U_MAX:g} u_max, where the integrator is accurate"),
        )
        per_step = sample_per_step(times, torque, geometry.control_dt_s)
        phi0 = None if args.phi0_deg is None else math.radians(args.phi0_deg)
        logger = None
        if args.mcap:  # opened before simulating and closed whatever happens: a run cut short keeps its log
            from train.mcap.logger import SectionLogger

            logger = SectionLogger(
                args.mcap,
                geometry,
                [0],
                [friction],
                {
                    "command": "truss-rollout",
                    "torque_csv": str(args.torque_csv),
                    "phi0_rad": geometry.phi0_rad if phi0 is None else phi0,
                    "seed": "none (open loop)",
                },
                sim_dtype="float64",
                sim_device=args.device,
            )
        with removed_on_error(args.mcap):
            try:
                result = rollout_section(
                    per_step,
                    friction,
                    phi0,
                    device=args.device,
                    geometry=geometry,
                    on_step=logger.on_step if logger else None,
                )
            finally:
                if logger:
                    logger.close()
        write_csv(out, {k: result[k] for k in ("t_s", "phi_rad", "phidot_rad_s", "latched")})
        if result["t_latch_s"] is None:
            print(f"not latched by t = {result['t_s'][-1]:.2f} s (phi = {result['phi_rad'][-1]:.6f} rad); wrote {out}")
        else:
            print(
                f"latch time {result['t_latch_s']:.4f} s, latch velocity "
                f"{result['phidot_latch_rad_s']:.5f} rad/s; wrote {out}"
            )

    def bench(self, args, sizes, device: str, steps: int) -> tuple[list[dict], list[str]]:
        from kernels.geometry import load_section

        geometry = load_section()
        rows = []
        for n in sizes or DEFAULT_BENCH_SIZES["cuda" if device.startswith("cuda") else "cpu"]:
            warp_rate, warp_latched = bench_warp_section(n, device, steps, args.repeats, geometry)
            row = {"envs": n, "warp_env_steps_per_s": warp_rate, "latched": warp_latched}
            if not args.no_torch:
                torch_rate, _ = bench_torch_section(n, device, steps, args.repeats, geometry)
                row["torch_env_steps_per_s"] = torch_rate
                row["ratio"] = warp_rate / torch_rate
            rows.append(row)
            print(f"  {n} envs done", flush=True)
        lines = [f"{'envs':>10} {'warp env-steps/s':>17} {'torch env-steps/s':>18} {'ratio':>7} {'latched':>8}"]
        for r in rows:
            t = r.get("torch_env_steps_per_s", math.nan)
            lines.append(
                f"{r['envs']:>10} {r['warp_env_steps_per_s']:>17.3e} {t:>18.3e} "
                f"{r.get('ratio', math.nan):>7.1f} {r['latched']:>8}"
            )
        return rows, lines


SECTION = SectionStructure()
