"""truss-eval --structure ring --mismatch: a ring controller on random real-world rings and faults.

    truss-eval --structure ring --governor --ring-control FILE --mismatch AXES [--draws 1000] [--seed 0]
    truss-eval --structure ring --policy P --mismatch AXES ...            (a ring-trained policy)
               [--friction-nms LO,..,HI] [--hinge-scatter 0.1] [--capstan-mu-scale 0.7,1.3] [--json F]

AXES: comma-separated names of the axes of assets/ring-mismatch.toml (noise, delay, calibration,
tension-limit, mass, phi0, damper, all: every one of them at once; dead-motor, stuck-motor: the
faults, the faulty motor of ring j being j mod M, so that the draws cover every motor alike),
"axes" (each axis, then all), "faults" (both faults), "nominal" (no mismatch), or a .toml file
whose [mismatch] table gives the ranges (envs/ring_mismatch.py). Each axis is --draws rings of
the target's population (each ring's friction uniform over the range of --friction-nms, each
hinge's times 1 +- --hinge-scatter, mu_p times --capstan-mu-scale, all from --seed), each with
its own draw of the axis, one episode each.

Reported per axis: the share of rings in which every section meets the criterion (10 +- 0.5 s at
<= 0.1 rad/s), the share that latch every section by the episode's end (t_d + 5 s) at <= 0.1
rad/s, the worst latch velocity, the last latch, the peak tension at a section and its fastest
change (the first step from rest included), the mean motor energy and the worst latch shock (the
kinetic energy the plastic latches and stops took out of a ring, kernels.ring's impact_loss_j);
for a fault the share of the worst motor too.

The envs (torch) and the kernels are imported where used, after the flags were checked.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from train.cli import UsageError, atomic_write

AXIS_GROUPS = {"faults": ("dead-motor", "stuck-motor")}
EXTRA_AXES = ("nominal",)
GENTLE_RAD_S = 0.1  # the criterion's latch velocity


def axes_of(text: str, known: list[str]) -> list[str]:
    """The axes --mismatch names (checked)."""
    names = []
    for t in (x.strip() for x in str(text).split(",") if x.strip()):
        if t == "axes":
            names += [a for a in known if a not in AXIS_GROUPS["faults"]]
        elif t in AXIS_GROUPS:
            names += list(AXIS_GROUPS[t])
        elif t in known or t in EXTRA_AXES or t.endswith(".toml"):
            names.append(t)
        else:
            raise UsageError(
                f"--mismatch: unknown ring axis {t!r} (known: {', '.join([*known, *EXTRA_AXES])}, axes, faults, "
                "or a .toml file)"
            )
    if not names:
        raise UsageError("--mismatch is empty")
    return list(dict.fromkeys(names))


def axis_mismatch(name: str, axes: dict):
    from envs.ring_mismatch import RingMismatch, ring_mismatch_from_table
    from kernels.configfile import ConfigError, read_toml_with_base

    if name == "nominal":
        return RingMismatch()
    if not name.endswith(".toml"):
        return axes[name]
    try:
        table = read_toml_with_base(Path(name)).get("mismatch")  # a ring-control file's, its base's included
        if not isinstance(table, dict):
            raise ConfigError(f"--mismatch: {name} has no [mismatch] table")
        return ring_mismatch_from_table(table, name)
    except ConfigError as err:
        raise UsageError(str(err)) from None


def figures(deployments, impact_loss_j: np.ndarray, motors: int, mismatch, cost: int, deploy_time_s: float) -> dict:
    """The axis's figures over its rings (module docstring)."""
    from train.structures.ring_eval import ensemble_figures

    f = ensemble_figures(deployments, cost, deploy_time_s)
    gentle = [bool(d.latched.all()) and float(np.nanmax(d.latch_velocity_rad_s)) <= GENTLE_RAD_S for d in deployments]
    f["latched_gently_share"] = float(np.mean(gentle))
    f["worst_latch_shock_j"] = float(np.max(impact_loss_j))
    # how fast the tension at a section rose or fell at worst, its first step from rest included
    f["peak_tension_rate_n_s"] = max(
        float(np.abs(np.diff(np.vstack([np.zeros((1, d.tension_n.shape[1])), d.tension_n]), axis=0)).max())
        for d in deployments
    ) / (deployments[0].t_s[1] - deployments[0].t_s[0])
    if mismatch.dead_motor == "each" or mismatch.stuck_motor == "each":  # ring j's faulty motor is j mod M
        ok = np.array([d.success for d in deployments])
        shares = [float(ok[m::motors].mean()) for m in range(min(motors, len(ok)))]
        f["worst_motor"] = int(np.argmin(shares))
        f["worst_motor_success_share"] = float(min(shares))
    return f


def run_axis(controller_of, env_of, mismatch, draws: int, cost: int, deploy_time_s: float) -> dict:
    from envs.evaluate import run_episodes

    env = env_of(mismatch)
    labels = [0.0] * draws
    deployments = run_episodes(env, controller_of(env), labels, cost, deploy_time_s)
    impact = env.accumulators[3].cpu().numpy().astype(np.float64)
    return figures(deployments, impact, env.params.num_motors, mismatch, cost, deploy_time_s)


def format_row(name: str, f: dict) -> str:
    worst_motor = f"{100 * f['worst_motor_success_share']:>5.1f} (m{f['worst_motor']})" if "worst_motor" in f else ""
    return (
        f"{name:>14} {f['rings']:>6} {100 * f['success_share']:>6.1f} {100 * f['latched_gently_share']:>9.1f} "
        f"{f['worst_latch_velocity_rad_s']:>9.3f} {f['last_latch_s']:>8.2f} {f['peak_tension_n']:>9.3f} "
        f"{f['peak_tension_rate_n_s']:>9.1f} {f['mean_motor_work_j']:>9.4f} {f['worst_latch_shock_j']:>10.2e} "
        f"{worst_motor:>12}"
    )


def main(args, frictions) -> None:
    """The ring's mismatch evaluation (args as train.commands.truss_eval parses them; frictions checked)."""
    from envs.cases import load_case
    from envs.controllers.governor import RingGovernor
    from envs.ring_control import RingRandomization, load_ring_control
    from envs.ring_mismatch import RING_MISMATCH_FILE, load_ring_mismatch
    from kernels import section
    from kernels.configfile import ConfigError
    from kernels.geometry import load_section
    from kernels.ring import check_braking
    from train.structures import ring_eval

    base, geometry = ring_eval.ring_params_of(args.sections), load_section()
    section.check_friction(frictions, geometry, "--friction-nms", substeps=base.substeps)
    axes = load_ring_mismatch(RING_MISMATCH_FILE)
    names = axes_of(args.mismatch, list(axes))
    chosen = {name: axis_mismatch(name, axes) for name in names}
    case = load_case(3)
    if args.governor:
        if not args.ring_control:
            raise UsageError("--governor needs --ring-control FILE (the design it drives)")
        if not Path(args.ring_control).is_file():
            raise UsageError(f"--ring-control file not found: {args.ring_control}")
        control = load_ring_control(args.ring_control)
        try:
            params = dataclasses.replace(base, **{**control.design, "sections": base.sections})
        except (ConfigError, TypeError) as err:
            raise UsageError(f"--ring-control {args.ring_control}: design: {err}") from None
        env_kw = {}
        label = f"governor (estimating the friction) of {args.ring_control}"

        def controller_of(env):
            return RingGovernor(geometry, params, env.num_envs, control.governor, device=args.device)

    else:
        if args.policy is None:
            raise UsageError("--policy or --governor is required")
        module, meta, kind, params = ring_eval.load_ring_or_section_policy(args.policy, "--policy", base, args.device)
        if kind != "ring":
            raise UsageError("--mismatch on the ring takes a ring-trained policy (or --governor)")
        env_kw = {
            "nominal_tension_n": meta.get("nominal_tension_n"),
            "governor_residual_n": meta.get("governor_residual_n"),
            "governor_residual_fraction": meta.get("governor_residual_fraction"),
            "residual_outputs": meta.get("residual_outputs") or "per-motor",
            "governor_settings": ring_eval.governor_settings_of(meta, "policy.json"),
        }
        label = f"policy {args.policy}"

        def controller_of(env):
            return ring_eval.ring_controller(module)

    for name, m in chosen.items():
        try:
            m.check_motors(params.num_motors, f"--mismatch {name}")
        except ConfigError as err:
            raise UsageError(str(err)) from None
    try:
        randomization = RingRandomization(
            (min(frictions), max(frictions)), args.hinge_scatter, tuple(args.capstan_mu_scale)
        )
    except ConfigError as err:
        raise UsageError(str(err).replace("rings.hinge_scatter", "--hinge-scatter")) from None
    check_braking(params, geometry, randomization.highest_friction_nms, "--friction-nms times 1 + --hinge-scatter")

    def env_of(mismatch):
        return ring_eval.evaluation_env(
            case,
            [min(frictions)] * args.draws,
            geometry,
            params,
            args.device,
            randomization=randomization,
            mismatch=mismatch,
            seed=args.seed,
            **env_kw,
        )

    print(
        f"{label}, {params.num_motors} motor(s), {args.draws} rings per axis (friction {min(frictions):g} to "
        f"{max(frictions):g} N m s, each hinge x 1 +- {args.hinge_scatter:g}, mu_p x {args.capstan_mu_scale[0]:g} to "
        f"{args.capstan_mu_scale[1]:g}, seed {args.seed}); ok: every section within t_d +- 0.5 s at <= 0.1 rad/s",
        flush=True,
    )
    print(
        f"{'axis':>14} {'rings':>6} {'ok %':>6} {'gentle %':>9} {'worst v':>9} {'last s':>8} {'peak T N':>9} "
        f"{'dT/dt N/s':>9} {'energy J':>9} {'shock J':>10} {'worst motor':>12}",
        flush=True,
    )
    results = {}
    for name, m in chosen.items():
        results[name] = run_axis(controller_of, env_of, m, args.draws, case.cost, geometry.deploy_time_s)
        results[name]["mismatch"] = dataclasses.asdict(m)
        print(format_row(name, results[name]), flush=True)
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(
                {
                    "structure": "ring",
                    "controller": "governor" if args.governor else "policy",
                    "ring_control": args.ring_control,
                    "policy": args.policy,
                    "ring_params": dataclasses.asdict(params),
                    "draws": args.draws,
                    "seed": args.seed,
                    "friction_nms": [min(frictions), max(frictions)],
                    "hinge_scatter": args.hinge_scatter,
                    "capstan_mu_scale": list(args.capstan_mu_scale),
                    "machine": os.uname().machine,
                    "results": results,
                },
                f,
                indent=1,
                default=float,
            )
