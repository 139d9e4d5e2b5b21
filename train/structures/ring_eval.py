"""truss-eval --structure ring: a policy on the full ring, with every section's latch reported.

    truss-eval --structure ring --sections 24 --policy P [--friction-nms 0.0005,0.001,0.0015]
               [--plots DIR] [--json FILE] [--mcap FILE [--mcap-envs 0,1]] [--ring-policy P2]

One deterministic 15 s episode per friction, one ring each (float32, the training precision;
friction alike at every hinge). Per friction: every section's latch time and velocity, their
spread (max - min over the latched sections), the worst section (the fastest latch) and the
ring's deployment time (the last latch). --plots writes phi_k(t) of every section and the
per-section latch times and velocities (PNG); --mcap streams the evaluated rings of --policy
(kernels.ring state after every control step, train.mcap.logger.RingLogger); --ring-policy
evaluates a second policy, normally the ring-trained one, beside the first and prints the
change of the worst latch velocity and of the latch-time spread.

P is an exported policy (policy.pt2, a torch.export program, or TorchScript policy.pt) with its
policy.json, of one of two kinds:

- ring-trained (policy.json "structure": "ring"): input the ring's observation, every section's
  [phi_k, phidot_k] interleaved (t_s appended if it lists t_s), output the motor commands a_m in
  [0, 1], T_m = T_max a_m. Its sections and motor layout come from policy.json.
- section-trained (inputs ["phi_rad", "phidot_rad_s"] or those and "t_s"): its normalized
  hinge-torque command a (u = u_max clip(a, 0, 1), u_max from policy.json) is applied per motor:
  1. observation: of the motor's sections still free (phi_k below phi_latch - 1e-6 rad; latched
     hinges sit at phi_latch exactly), the slowest one j (smallest phi_k), [phi_j, phidot_j]
     (and t_s, the time since the deployment started). A motor whose sections have all latched
     observes [phi_latch, 0].
  2. command: the tension that gives section j's three V hinges the torque u,
     T = clip(u / (r_p f_j), 0, T_max), f_j the mean capstan factor of section j's three pulleys
     (tension there over the motor's, exp(-mu_p beta i) at the cable's i-th pulley); the motor
     command is T / T_max. Sections nearer the motor get more torque (f_k > f_j), farther ones less.
  Why the slowest section: the ring is deployed when its last section latches, and the section
  policy's deadline logic (push, then brake to a gentle latch at 10 s) is meant for the section
  that still has to get there; following the mean, the fastest section or the section at the
  motor, the case-3 policy lets a 24-section ring stall short of straight (2 of 24 latch or none)
  once the leading sections are nearly straight. Why u / (r_p f_j): the cable's torque at a hinge
  is r_p times the tension arriving there, so this is the one tension that gives the observed
  section exactly the policy's torque; the section's u_max maps to at most u_max / (r_p f_j)
  (0.2 N at the motor, about 0.6 N at the far end of 24 sections), well inside T_max.
  envs.ring_env.RingSectionActor applies the same map, so a ring actor initialized from a
  section checkpoint commands exactly this before fine-tuning.

The envs, torch, the kernels and matplotlib are imported where used (train/structures/base.py
says why).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from envs.score import deployment_score
from kernels.configfile import ConfigError
from train.cli import UsageError, atomic_write, parse_float, removed_on_error
from train.policy_io import check_section_inputs, file_sha256, load_module, probe_policy, read_policy_json
from train.schedule import MAX_SECTIONS

# The envs, torch and the kernels are imported where used (train/structures/base.py says why).


def section_controller(module, meta: dict, geometry, params):
    """A section-trained policy driving the ring as the module docstring describes."""
    import torch

    from envs.ring_env import motor_command, ring_features
    from kernels.ring import motor_groups, section_factors

    n = params.sections
    groups = torch.as_tensor(motor_groups(params))
    factors = torch.as_tensor(section_factors(params), dtype=torch.float32)
    uses_time = "t_s" in meta["inputs"]
    u_max = float(meta["u_max_nm"])

    def control(obs, t_s):
        pairs = obs["policy"][:, : 2 * n].reshape(-1, n, 2)
        feats, f_j, _ = ring_features(pairs[..., 0], pairs[..., 1], groups, factors, geometry.phi_latch_rad)
        x = feats[..., :2]
        if uses_time:
            x = torch.cat([x, t_s.reshape(-1, 1, 1).expand(-1, x.shape[1], 1).to(x.dtype)], dim=-1)
        a = module(x.reshape(-1, x.shape[-1])).reshape(f_j.shape)
        return motor_command(a, f_j, u_max, params.pulley_radius_m, params.tension_max_n)

    return control


def ring_controller(module):
    """A ring-trained policy: the ring observation in, the motor commands out."""
    return lambda obs, t_s: module(obs["policy"])


def evaluate_ring(
    controller,
    case,
    frictions_nms,
    geometry=None,
    params=None,
    device: str = "cpu",
    phi0_rad=None,
    on_step=None,
    hinge_friction_nms=None,
    nominal_tension_n=None,
    capstan_mu=None,
    governor_residual_n=None,
    residual_outputs="per-motor",
    governor_settings=None,
    governor_residual_fraction=None,
) -> list:
    """One deterministic episode per friction, one ring each (all in one batch; envs.evaluate.
    run_episodes: `on_step(frame)`, an envs.frames.StepFrame of the rings' kernels.ring
    state, at t = 0 and after every control step). hinge_friction_nms (R, N, 3), if given, is each
    ring's hinge friction (frictions_nms then only labels the rings); nominal_tension_n: the
    controller's action a is a tension T = T_nom exp(a) (a whole-ring controller,
    envs.ring_control), not the command T / T_max; governor_residual_n (or _fraction): the action
    is a residual tension over the governor's (envs.controllers.governor, of `governor_settings`), added
    in newtons (or scaling it), per motor or shared (`residual_outputs`);
    capstan_mu: each ring's real mu_p (R,)
    (default the ring file's)."""
    from envs.evaluate import run_episodes

    frictions = [float(c) for c in frictions_nms]
    env = evaluation_env(
        case,
        frictions,
        geometry,
        params,
        device,
        phi0_rad=phi0_rad,
        hinge_friction_nms=hinge_friction_nms,
        nominal_tension_n=nominal_tension_n,
        capstan_mu=capstan_mu,
        governor_residual_n=governor_residual_n,
        residual_outputs=residual_outputs,
        governor_settings=governor_settings,
        governor_residual_fraction=governor_residual_fraction,
    )
    return run_episodes(env, controller, frictions, case.cost, env.geometry.deploy_time_s, on_step)


def evaluation_env(
    case,
    frictions_nms,
    geometry,
    params,
    device: str = "cpu",
    phi0_rad=None,
    hinge_friction_nms=None,
    graph_safe: bool = False,
    **controller,
):
    """evaluate_ring's env: one ring per friction (or per row of hinge_friction_nms), auto_reset
    off; `controller`: the RingDeployEnv keywords of the action's form (nominal_tension_n,
    capstan_mu, the governor residual's)."""
    from envs.ring_env import RingDeployEnv

    frictions = [float(c) for c in frictions_nms]
    return RingDeployEnv(
        case,
        len(frictions),
        device=device,
        geometry=geometry,
        params=params,
        friction_nms=frictions if hinge_friction_nms is None else np.asarray(hinge_friction_nms),
        phi0_range_rad=None if phi0_rad is None else (phi0_rad, phi0_rad),
        auto_reset=False,
        graph_safe=graph_safe,
        **controller,
    )


def ensemble_figures(deployments: list, cost: int, deploy_time_s: float) -> dict:
    """Over an ensemble of rings: the share in which every section meets the criterion, the worst
    latch velocity, the last latch, the largest spread, the peak tension and the mean motor
    energy, and the score that chooses the best policy (the mean envs.score.deployment_score: lower is better)."""
    figs = [d.figures() for d in deployments]
    scores = [deployment_score(d, cost, deploy_time_s) for d in deployments]

    def over_rings(key, reduce):
        values = [f[key] for f in figs if math.isfinite(f[key])]
        return float(reduce(values)) if values else math.nan

    return {
        "rings": len(figs),
        "success_share": float(np.mean([f["success"] for f in figs])),
        "all_latched_share": float(np.mean([f["latched"] for f in figs])),
        "worst_latch_velocity_rad_s": over_rings("latch_velocity_rad_s", max),
        "first_latch_s": over_rings("first_latch_s", min),
        "last_latch_s": over_rings("t_latch_s", max),
        "max_spread_s": over_rings("latch_time_spread_s", max),
        "peak_tension_n": over_rings("peak_tension_n", max),
        "mean_motor_work_j": float(np.mean([f["motor_work_j"] for f in figs])),
        "score": float(np.mean(scores)),
        "median_score": float(np.median(scores)),
    }


def evaluation_ensemble(args, frictions, params):
    """truss-eval's --rings-per-friction, --hinge-scatter, --capstan-mu-scale and --seed as a
    RingEnsemble (None where they ask for one plain ring per friction)."""
    from envs.ring_control import RingRandomization, design_capstan_mu, ensemble_rings
    from kernels.bounds import check_capstan_mu
    from kernels.geometry import load_section
    from kernels.ring import check_braking

    k, scatter, scale = args.rings_per_friction, args.hinge_scatter, tuple(args.capstan_mu_scale)
    randomization = RingRandomization((min(frictions), max(frictions)), scatter, scale)  # checked: check_eval_args
    try:
        check_braking(
            params, load_section(), randomization.highest_friction_nms, "--friction-nms times 1 + --hinge-scatter"
        )
        check_capstan_mu(design_capstan_mu(params) * scale[1], "the design's mu_p times --capstan-mu-scale's HIGH")
    except ValueError as err:
        raise UsageError(str(err)) from None
    if k == 1 and scatter == 0.0 and scale == (1.0, 1.0):
        return None  # one plain ring per friction
    return ensemble_rings(randomization, frictions, k, params, args.seed)


def evaluation_rings(args, frictions, params):
    """(ensemble or None, each ring's friction label, evaluate_ring's keywords for the ensemble's
    hinge frictions and cables)."""
    ensemble = evaluation_ensemble(args, frictions, params)
    if ensemble is None:
        return None, frictions, {}
    return (
        ensemble,
        ensemble.friction_nms,
        {"hinge_friction_nms": ensemble.hinge_friction_nms, "capstan_mu": ensemble.capstan_mu},
    )


def ensemble_table(label: str, deployments: list, cost: int, deploy_time_s: float) -> dict:
    """Print and return the ensemble's figures per friction and over all its rings."""
    rows = {
        f"{c:g}": ensemble_figures([d for d in deployments if d.friction_nms == c], cost, deploy_time_s)
        for c in dict.fromkeys(d.friction_nms for d in deployments)
    }
    rows["all"] = ensemble_figures(deployments, cost, deploy_time_s)
    print(f"{label}: every section within t_d +- 0.5 s at <= 0.1 rad/s ('ok'), over each friction's rings")
    print(
        f"{'friction N m s':>15} {'rings':>6} {'ok %':>6} {'latched %':>9} {'worst v':>9} {'first s':>8} "
        f"{'last s':>8} {'spread s':>9} {'peak T N':>9} {'energy J':>9}"
    )
    for name, f in rows.items():
        print(
            f"{name:>15} {f['rings']:>6} {100 * f['success_share']:>6.1f} {100 * f['all_latched_share']:>9.1f} "
            f"{f['worst_latch_velocity_rad_s']:>9.3f} {f['first_latch_s']:>8.2f} {f['last_latch_s']:>8.2f} "
            f"{f['max_spread_s']:>9.2f} {f['peak_tension_n']:>9.3f} {f['mean_motor_work_j']:>9.4f}"
        )
    return rows


def plot_ring(results: dict, out_dir: Path, deploy_time_s: float) -> list[Path]:
    """results: {label: [envs.evaluate.Deployment per friction]} -> phi_k(t) of every section, and the
    per-section latch times and velocities."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    labels = list(results)
    rows = len(next(iter(results.values())))
    fig, axes = plt.subplots(
        rows, len(labels), figsize=(7 * len(labels), 3.6 * rows), squeeze=False, sharex=True, sharey=True
    )
    for col, label in enumerate(labels):
        for row, d in enumerate(results[label]):
            ax = axes[row, col]
            n = d.phi_rad.shape[1]
            colors = plt.cm.viridis(np.linspace(0, 1, n))
            for k in range(n):
                ax.plot(d.t_s, np.degrees(d.phi_rad[:, k]), color=colors[k], lw=0.9)
                if d.latched[k]:
                    ax.plot(d.t_latch_s[k], 180.0, "o", color=colors[k], ms=3)
            ax.axvline(deploy_time_s, color="k", lw=0.8, ls="--")
            f = d.figures()
            worst = (
                f"worst v {f['latch_velocity_rad_s']:.3f} rad/s (section {f['worst_section']}), "
                f"spread {f['latch_time_spread_s']:.2f} s"
                if f["worst_section"] is not None
                else "no latch"
            )
            ax.set_title(
                f"{label}, c = {d.friction_nms:g} N m s: {f['sections_latched']}/{n} latched, {worst}", fontsize=8
            )
            ax.set_ylabel("phi_k [deg]")
            ax.grid(alpha=0.3)
        axes[-1, col].set_xlabel("t [s] (colour: section 0 dark .. N-1 light)")
    fig.tight_layout()
    phi_path = out_dir / "ring_phi_sections.png"
    fig.savefig(phi_path, dpi=100)
    plt.close(fig)

    fig, (ax_t, ax_v) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for label in labels:
        for d in results[label]:
            k = np.arange(d.t_latch_s.size)
            name = f"{label}, c = {d.friction_nms:g}"
            ax_t.plot(k, d.t_latch_s, "o-", ms=3, label=name)
            ax_v.plot(k, d.latch_velocity_rad_s, "o-", ms=3, label=name)
    ax_t.axhline(deploy_time_s, color="k", lw=0.8, ls="--")
    ax_t.set_ylabel("latch time [s]")
    ax_v.set_ylabel("latch velocity [rad/s]")
    ax_v.set_xlabel("section k")
    ax_t.legend(fontsize=7)
    for ax in (ax_t, ax_v):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    latch_path = out_dir / "ring_latch_per_section.png"
    fig.savefig(latch_path, dpi=100)
    plt.close(fig)
    return [phi_path, latch_path]


def ring_params_of(sections):
    from kernels.ring import load_ring

    if isinstance(sections, bool) or not isinstance(sections, int) or not 3 <= sections <= MAX_SECTIONS:
        raise UsageError(f"--sections must lie in [3, {MAX_SECTIONS}], got {sections!r}")
    from kernels.geometry import load_section
    from kernels.ring import check_design

    try:
        params = dataclasses.replace(load_ring(), sections=sections)
        check_design(params, load_section(), f"--sections {sections} with assets/ring.toml")
    except ValueError as err:  # RingParams' own checks (ConfigError), the design's on its section
        raise UsageError(f"--sections {sections}: {err}" if "--sections" not in str(err) else str(err)) from None
    return params


def load_ring_or_section_policy(path, flag: str, params, device: str = "cpu"):
    """(module, policy.json, kind "ring" | "section", ring params the policy runs on); checked
    before any simulation: inputs, u_max, and a ring policy's sections and motor layout."""
    from envs.ring_control import check_governor_residual, check_nominal_tension
    from kernels.geometry import load_section
    from kernels.ring import check_design, motors_of_layout

    if not Path(path).is_file():
        raise UsageError(f"{flag} file not found: {path}")
    meta_path, meta = read_policy_json(path, flag)
    module = load_module(path, device, flag)
    if meta.get("structure") == "ring":
        layout = meta.get("motor_layout", "one")
        try:
            motors = motors_of_layout(layout)
        except ConfigError:
            raise UsageError(
                f"{flag}: unknown motor layout {layout!r} in policy.json (known: one, two or a number of motors)"
            ) from None
        sections = meta.get("sections")
        if isinstance(sections, bool) or not isinstance(sections, int) or not 3 <= sections <= MAX_SECTIONS:
            raise UsageError(
                f"{meta_path}: policy.json sections must be the ring's number of sections, a whole number in "
                f"[3, {MAX_SECTIONS}], got {sections!r}"
            )
        if sections != params.sections:
            raise UsageError(
                f"--sections {params.sections} does not match {flag}'s ring of {sections} sections "
                f"({meta_path}: sections)"
            )
        try:
            if isinstance(meta.get("ring_params"), dict):  # a whole-ring controller: its own design
                saved = meta["ring_params"]
                design = {k: tuple(v) if isinstance(v, list) else v for k, v in saved.items()}
                ring_params = dataclasses.replace(params, **design)
            else:
                ring_params = dataclasses.replace(params, motors=motors)
        except (ConfigError, TypeError) as err:
            raise UsageError(f"{meta_path}: {err}") from None
        try:  # the design it was trained on, against the integrator's bounds (a tension of 1e308: NaN)
            check_design(ring_params, load_section(), f"{meta_path}: policy.json ring_params")
        except ValueError as err:
            raise UsageError(str(err)) from None
        expected = [name for k in range(params.sections) for name in (f"phi_{k}_rad", f"phidot_{k}_rad_s")]
        if meta["inputs"] not in (expected, expected + ["t_s"]):
            raise UsageError(
                f"{meta_path}: policy.json inputs must be phi_k_rad, phidot_k_rad_s for k = 0.."
                f"{params.sections - 1} (and t_s) for a ring policy, got {len(meta['inputs'])} names"
            )
        outputs = meta.get("residual_outputs") or "per-motor"
        try:  # the checks the ring env makes of these, before any work
            check_nominal_tension(meta.get("nominal_tension_n"))
            check_governor_residual(meta.get("governor_residual_n"), meta.get("governor_residual_fraction"), outputs)
        except ValueError as err:
            raise UsageError(f"{meta_path}: policy.json {err}") from None
        governor_settings_of(meta, meta_path)
        probe_policy(module, len(meta["inputs"]), 1 if outputs == "shared" else ring_params.num_motors, path, flag)
        return module, meta, "ring", ring_params
    check_section_inputs(meta, str(meta_path))
    if meta.get("tracking") is not None:
        raise UsageError(
            f"{flag}: {path} is a residual over the section's tracking law (policy.json tracking); "
            f"on the ring a section policy commands the tension itself"
        )
    u_max = meta.get("u_max_nm")
    if not isinstance(u_max, (int, float)) or isinstance(u_max, bool) or not (math.isfinite(u_max) and u_max > 0):
        raise UsageError(f"{meta_path}: policy.json u_max_nm must be a number > 0, got {u_max!r}")
    probe_policy(module, len(meta["inputs"]), 1, path, flag)
    return module, meta, "section", params


def governor_settings_of(meta: dict, meta_path):
    """The governor a residual policy was trained over (policy.json "governor"; the defaults for
    a policy.json without one)."""
    from envs.controllers.governor import GovernorSettings

    saved = meta.get("governor") or {}
    if not isinstance(saved, dict):
        raise UsageError(f"{meta_path}: policy.json governor must be a table of settings, got {saved!r}")
    try:
        return GovernorSettings(**saved)
    except (TypeError, ValueError) as err:
        raise UsageError(f"{meta_path}: policy.json governor: {err}") from None


def _print_results(label, path, kind, meta, params, deployments) -> None:
    print(
        f"{label} {path} ({kind}-trained, case {meta.get('case', 3)}) on a {params.sections}-section ring "
        f"({params.support}, motor layout {params.motor_layout})"
        + ("; observes each motor's slowest free section" if kind == "section" else "")
    )
    print(
        f"{'friction N m s':>15} {'latched':>8} {'first s':>8} {'last s':>8} {'spread s':>9} "
        f"{'worst v rad/s':>14} {'section':>8} {'mean v':>8} {'v spread':>9} {'ok':>3}"
    )
    for d in deployments:
        f = d.figures()
        print(
            f"{f['friction_nms']:>15.5f} {f['sections_latched']:>4}/{f['sections']:<3} {f['first_latch_s']:>8.3f} "
            f"{f['t_latch_s']:>8.3f} {f['latch_time_spread_s']:>9.3f} {f['latch_velocity_rad_s']:>14.4f} "
            f"{'-' if f['worst_section'] is None else f['worst_section']:>8} {f['mean_latch_velocity_rad_s']:>8.4f} "
            f"{f['latch_velocity_spread_rad_s']:>9.4f} {'yes' if f['success'] else 'no':>3}"
        )
    print("per section: latch time s / latch velocity rad/s, one column per friction")
    for k in range(params.sections):
        cells = [
            ("-" if not d.latched[k] else f"{d.t_latch_s[k]:7.3f} / {d.latch_velocity_rad_s[k]:.4f}")
            for d in deployments
        ]
        print(f"{k:>6}  " + "   ".join(f"{c:>18}" for c in cells))


def ring_logger(args, geometry, params, mcap_envs, rings, case, controller: dict):
    """truss-eval's RingLogger for --mcap, opened before simulating (and closed by the caller
    whatever happens: a run cut short keeps its log); controller: what drove the rings, for the
    file's metadata."""
    from envs.section_env import warp_device
    from train.mcap.logger import RingLogger

    return RingLogger(
        args.mcap,
        geometry,
        params,
        mcap_envs,
        rings,
        {"command": "truss-eval --structure ring", "case_number": case.number, "seed": 0, "case": dict(case.raw)}
        | controller,
        num_envs=len(rings),
        sim_dtype="float32",
        sim_device=warp_device(args.device),
    )


def check_deploy_time(text) -> float:
    """--deploy-time-s: the governor's deadline [s], in [1, 60]."""
    t_d = parse_float(text, "--deploy-time-s")
    if not (math.isfinite(t_d) and 1.0 <= t_d <= 60.0):
        raise UsageError(f"--deploy-time-s must lie in [1, 60] s, got {text!r}")
    return t_d


def main_governor(args, frictions, base, geometry, mcap_envs) -> None:
    """truss-eval --structure ring --governor: the model-based controller (envs/controllers/governor.py)
    on the design of --ring-control, over the rings the ensemble flags ask for (frictions
    checked by main_ring)."""
    from envs.cases import load_case
    from envs.controllers.governor import RingGovernor
    from envs.ring_control import load_ring_control
    from kernels.ring import check_design

    if not Path(args.ring_control).is_file():
        raise UsageError(f"--ring-control file not found: {args.ring_control}")
    control = load_ring_control(args.ring_control)
    try:
        params = dataclasses.replace(base, **{**control.design, "sections": base.sections})
        check_design(params, geometry, f"--ring-control {args.ring_control} on --sections {base.sections}")
    except (ConfigError, TypeError, ValueError) as err:
        raise UsageError(f"--ring-control {args.ring_control}: design: {err}") from None
    if args.deploy_time_s is not None:  # checked by check_deploy_time
        t_d = check_deploy_time(args.deploy_time_s)
        geometry = dataclasses.replace(geometry, deploy_time_s=t_d, episode_s=max(geometry.episode_s, t_d + 5.0))
    _, rings, ring_kw = evaluation_rings(args, frictions, params)
    told = rings if args.governor_told else None
    governor = RingGovernor(geometry, params, len(rings), control.governor, friction_nms=told, device=args.device)
    case = load_case(3)
    knows = "told" if args.governor_told else "estimating"
    label = (
        f"governor ({knows} the friction), {params.num_motors} motor(s), {params.grading} pulleys, "
        f"t_d {geometry.deploy_time_s:g} s"
    )
    logger = None
    if args.mcap:
        described = {
            "ring_control": str(args.ring_control),
            "told_friction": bool(args.governor_told),
            "settings": dataclasses.asdict(control.governor),
        }
        logger = ring_logger(args, geometry, params, mcap_envs, rings, case, {"governor": described})
    with removed_on_error(args.mcap):
        try:
            on_step = logger.on_step if logger else None
            deployments = evaluate_ring(
                governor, case, rings, geometry, params, args.device, on_step=on_step, **ring_kw
            )
        finally:
            if logger:
                logger.close()
    summary = ensemble_table(label, deployments, case.cost, geometry.deploy_time_s)
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(
                {
                    "structure": "ring",
                    "controller": "governor",
                    "told_friction": bool(args.governor_told),
                    "ring_control": str(args.ring_control),
                    "governor_settings": dataclasses.asdict(control.governor),
                    "ring_params": dataclasses.asdict(params),
                    "rings_per_friction": args.rings_per_friction,
                    "hinge_scatter": args.hinge_scatter,
                    "seed": args.seed,
                    "deploy_time_s": geometry.deploy_time_s,
                    "results": summary,
                },
                f,
                indent=1,
                default=float,
            )
    if args.plots:
        shown = {"governor": deployments[:: args.rings_per_friction]}
        print("plots: " + ", ".join(str(p) for p in plot_ring(shown, Path(args.plots), geometry.deploy_time_s)))
    if args.mcap:
        print(f"mcap: {args.mcap}")


def main_ring(args, frictions, mcap_envs) -> None:
    """The ring branch of truss-eval (args as train.commands.truss_eval parses them)."""
    from envs.cases import load_case
    from kernels import section
    from kernels.geometry import load_section

    base = ring_params_of(args.sections)
    geometry = load_section()
    # the ring's hinge friction has the same unsplit RK4 step; its instability shows between 0.007 and
    # 0.01 N m s (a 6-section ring coasting after a push speeds up from 0.38 to 4.2 rad/s at 0.01), so
    # the section's bound (0.0056) keeps the ring inside its stable range too
    section.check_friction(frictions, geometry, "--friction-nms", substeps=base.substeps)
    if args.governor:
        return main_governor(args, frictions, base, geometry, mcap_envs)
    module, meta, kind, params = load_ring_or_section_policy(args.policy, "--policy", base, args.device)
    second = None
    if args.ring_policy:
        second = load_ring_or_section_policy(args.ring_policy, "--ring-policy", base, args.device)
        if second[3].motor_layout != params.motor_layout:
            raise UsageError(
                f"--ring-policy drives motor layout {second[3].motor_layout!r}, --policy "
                f"{params.motor_layout!r}: compare policies on one ring"
            )
    case = load_case(int(meta.get("case", 3)), paper_form=bool(meta.get("paper_form", False)))

    def controller(mod, m, k, p):
        return section_controller(mod, m, geometry, p) if k == "section" else ring_controller(mod)

    ensemble, rings, ring_kw = evaluation_rings(args, frictions, params)

    def kw(m):
        return {
            **ring_kw,
            "nominal_tension_n": m.get("nominal_tension_n"),
            "governor_residual_n": m.get("governor_residual_n"),
            "governor_residual_fraction": m.get("governor_residual_fraction"),
            "residual_outputs": m.get("residual_outputs") or "per-motor",
            "governor_settings": governor_settings_of(m, "policy.json"),
        }

    logger = None
    if args.mcap:
        policy = {
            "path": str(args.policy),
            "kind": kind,
            "sha256": file_sha256(args.policy),
            "policy.json": json.dumps(meta),
        }
        logger = ring_logger(args, geometry, params, mcap_envs, rings, case, {"policy": policy})
    with removed_on_error(args.mcap):
        try:
            results = {
                "policy": evaluate_ring(
                    controller(module, meta, kind, params),
                    case,
                    rings,
                    geometry,
                    params,
                    args.device,
                    on_step=logger.on_step if logger else None,
                    **kw(meta),
                )
            }
        finally:
            if logger:
                logger.close()
    if second:
        results["ring_policy"] = evaluate_ring(
            controller(second[0], second[1], second[2], second[3]),
            case,
            rings,
            geometry,
            second[3],
            args.device,
            **kw(second[1]),
        )
    if ensemble is not None:
        summary = {
            label: ensemble_table(label, res, case.cost, geometry.deploy_time_s) for label, res in results.items()
        }
        if args.json:
            with atomic_write(args.json) as f:
                json.dump(
                    {
                        "structure": "ring",
                        "sections": params.sections,
                        "ring_params": dataclasses.asdict(params),
                        "policy": str(args.policy),
                        "policy_sha256": file_sha256(args.policy),
                        "policy_kind": kind,
                        "ring_policy": args.ring_policy,
                        "ensemble": {
                            "rings_per_friction": args.rings_per_friction,
                            "hinge_scatter": args.hinge_scatter,
                            "capstan_mu": ensemble.capstan_mu.tolist(),
                            "seed": args.seed,
                        },
                        "results": summary,
                    },
                    f,
                    indent=1,
                    default=float,
                )
        if args.plots:
            shown = {label: res[:: args.rings_per_friction] for label, res in results.items()}
            print("plots: " + ", ".join(str(p) for p in plot_ring(shown, Path(args.plots), geometry.deploy_time_s)))
        if args.mcap:
            print(f"mcap: {args.mcap}")
        return
    _print_results("policy", args.policy, kind, meta, params, results["policy"])
    if second:
        print()
        _print_results("ring policy", args.ring_policy, second[2], second[1], second[3], results["ring_policy"])
        print()
        print(f"{'friction N m s':>15} {'worst v: policy -> ring policy':>32} {'spread s: policy -> ring policy':>33}")
        for a, b in zip(results["policy"], results["ring_policy"]):
            fa, fb = a.figures(), b.figures()
            print(
                f"{fa['friction_nms']:>15.5f} {fa['latch_velocity_rad_s']:>14.4f} -> "
                f"{fb['latch_velocity_rad_s']:<14.4f} "
                f"{fa['latch_time_spread_s']:>15.3f} -> {fb['latch_time_spread_s']:<15.3f}"
            )
    if args.json:
        doc = {
            "structure": "ring",
            "sections": params.sections,
            "support": params.support,
            "motor_layout": params.motor_layout,
            "case": case.number,
            "policy": str(args.policy),
            "policy_sha256": file_sha256(args.policy),
            "policy_kind": kind,
            "observed_section": "slowest free section per motor" if kind == "section" else "ring observation",
            "deployments": [d.summary() for d in results["policy"]],
        }
        if second:
            doc["ring_policy"] = {
                "path": str(args.ring_policy),
                "sha256": file_sha256(args.ring_policy),
                "kind": second[2],
                "deployments": [d.summary() for d in results["ring_policy"]],
            }
        with atomic_write(args.json) as f:
            json.dump(doc, f, indent=1, default=float)
    if args.plots:
        named = {f"{kind}-trained": results["policy"]}
        if second:
            named = {
                f"--policy ({kind}-trained)": results["policy"],
                f"--ring-policy ({second[2]}-trained)": results["ring_policy"],
            }
        written = plot_ring(named, Path(args.plots), geometry.deploy_time_s)
        print("plots: " + ", ".join(str(p) for p in written))
    if args.mcap:
        print(f"mcap: {args.mcap}")
