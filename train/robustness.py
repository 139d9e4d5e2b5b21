"""truss-eval --mismatch / --baseline: success over random draws of the model-to-real mismatches.

    truss-eval --policy P --mismatch all|mass|phi0|friction|hinge-friction|noise|delay|torque-limit|nominal|axes
               [--draws 1000] [--seed 0] [--failing K] [--json F]
    truss-eval --baseline open-loop|tracking-true|tracking-nominal --mismatch axes ...
    truss-eval --policy P --mismatch RANGES.toml ...      (the ranges of a file's [mismatch] table)

Each axis (envs/mismatch.py EVAL_AXES; "all": every axis at once; "axes": each axis, then all;
a .toml file: the ranges of its [mismatch] table, as a case file's) is N seeded draws, one env
each, one episode. Reported per axis: the success rate (latch within 10 +- 0.5 s at no more
than 0.1 rad/s, the project's criterion), the target rate (10 +- 0.3 s at 0.05 rad/s, the
robust recipe's target), the draws that never latch, the worst latch time (the
farthest from 10 s) and the worst latch velocity, and what the worst draw drew. --failing K
lists each axis's K worst failing draws, each as the [mismatch] table that pins that one
structure (a case file to fine-tune on: docs/robustness.md, "Fine-tuning on one real structure").

The envs (torch) and the baselines are imported where used, after the flags were checked.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
from pathlib import Path

import numpy as np

from train.cli import UsageError, atomic_write, check_device, check_writable

AXES = ("mass", "phi0", "friction", "hinge-friction", "noise", "delay", "torque-limit", "all")
EXTRA_AXES = ("nominal",)  # no mismatch: the nominal model (one draw tells all)
TARGET_TIME_TOL_S, TARGET_VELOCITY_RAD_S = 0.3, 0.05


def add_arguments(parser) -> None:
    """The flags of the evaluation over draws, as one argparse group of truss-eval."""
    g = parser.add_argument_group("mismatch evaluation (train/robustness.py)")
    g.add_argument(
        "--mismatch",
        default=None,
        metavar="AXIS",
        help=f"evaluate over random draws of a mismatch: {', '.join(AXES)}, 'axes' (each, then all), "
        "or a .toml file whose [mismatch] table gives the ranges",
    )
    g.add_argument("--draws", type=int, default=1000, help="random draws per axis (default 1000)")
    g.add_argument(
        "--failing",
        type=int,
        default=0,
        metavar="K",
        help="list each axis's K worst failing draws, each as the [mismatch] table that pins it (and in --json)",
    )
    # --seed (the draws' seed) is truss-eval's own, shared with the ring ensemble
    g.add_argument(
        "--baseline",
        default=None,
        metavar="NAME",
        help="a classical baseline instead of --policy: open-loop, tracking-true, tracking-nominal",
    )
    g.add_argument(
        "--tracking-gains",
        default=None,
        metavar="OMEGA,ZETA",
        help="tracking-true, tracking-nominal: the law's omega [rad/s] and zeta (default 12,1)",
    )
    g.add_argument(
        "--open-loop-csv",
        default=None,
        help="open-loop: the t_s,torque_nm schedule (default assets/baselines/open_loop_nominal.csv)",
    )


def wanted(args) -> bool:
    return args.mismatch is not None or args.baseline is not None


def parse_axes(text: str) -> list[str]:
    names = list(AXES) if text == "axes" else [t.strip() for t in text.split(",") if t.strip()]
    for name in names:
        if name not in AXES + EXTRA_AXES and not name.endswith(".toml"):
            raise UsageError(
                f"--mismatch: unknown axis {name!r} (known: {', '.join(AXES + EXTRA_AXES)}, axes, or a .toml file)"
            )
    if not names:
        raise UsageError("--mismatch is empty")
    return names


def axis_mismatch(name: str):
    """The envs.mismatch.Mismatch of an axis: by name (envs.mismatch.axis), or the ranges of a
    .toml file's [mismatch] table (checked as a case file's)."""
    from envs import mismatch as mm
    from kernels.configfile import ConfigError, read_toml

    if not name.endswith(".toml"):
        return mm.axis(name)
    try:
        table = read_toml(name).get("mismatch")
        if not isinstance(table, dict):
            raise ConfigError(f"--mismatch: {name} has no [mismatch] table")
        return mm.from_table(table, source=name)
    except ConfigError as err:
        raise UsageError(str(err)) from None


def draw_scores(result, deploy_time_s: float) -> np.ndarray:
    """Each draw's badness: the criterion's score (> 1 fails), unlatched ones first (stopped farthest short)."""
    return np.where(
        result.latched,
        np.maximum(
            np.abs(np.nan_to_num(result.t_latch_s) - deploy_time_s) / 0.5,
            np.nan_to_num(result.latch_velocity_rad_s) / 0.1,
        ),
        10.0 + (np.pi - result.phi_end_rad),
    )


def selection_verdict(policy, case, geometry) -> dict:
    """A section policy module over the case's [selection] draws (envs.mismatch.Selection): the
    score that chooses the best policy (lower is better), the share of the draws that fail the
    criterion with the mean draw score (clipped at 10) / 11 as a fraction of one more failure to
    order equal counts, and the figures behind it."""
    from envs import mismatch as mm
    from envs.controllers.section_baselines import PolicyController
    from envs.evaluate import evaluate_draws
    from train.policy_io import SECTION_INPUTS

    sel = case.selection
    inputs = SECTION_INPUTS[bool(case.observation.get("actor_time"))]  # what the exported policy takes
    controller = PolicyController(policy, inputs, geometry.u_max_nm)
    res = evaluate_draws(controller, case, mm.axis(sel.axis), draws=sel.draws, seed=sel.seed, geometry=geometry)
    t_d = geometry.deploy_time_s
    success = res.success(deploy_time_s=t_d)
    mean_score = float(np.minimum(draw_scores(res, t_d), 10.0).mean())
    return {
        "score": (float((~success).sum()) + mean_score / 11.0) / sel.draws,  # the tie-break < one failure
        "selection": {
            "axis": sel.axis,
            "draws": sel.draws,
            "seed": sel.seed,
            "success_share": float(success.mean()),
            "mean_draw_score": mean_score,
        },
    }


def _sig(x: float) -> float:
    return float(f"{float(x):.6g}")


def pinned_table(result, i: int) -> dict:
    """Draw i of an envs.evaluate.DrawResults as the [mismatch] table of that one structure: each
    range pinned to what the draw drew (6 significant digits), the noise's spreads kept."""
    m, p = result.mismatch, result.parameters
    out = {}
    if m.rod_mass_frac:
        out["rod_mass_factors"] = [_sig(f) for f in p["rod_mass_factors"][i]]
    if m.phi0_deg is not None:
        out["phi0_deg"] = [_sig(np.degrees(p["phi0_rad"][i]))] * 2
    if m.friction_nms is not None:  # the drawn c, before the per-hinge factors
        c = p["hinge_friction_nms"][i][0] / p["hinge_factors"][i][0] if m.hinge_friction_frac else p["friction_nms"][i]
        out["friction_nms"] = [_sig(c)] * 2
    if m.hinge_friction_frac:
        out["hinge_friction_factors"] = [_sig(f) for f in p["hinge_factors"][i]]
    for key in ("phi_noise_rad", "phidot_noise_rad_s"):
        if getattr(m, key):
            out[key] = getattr(m, key)
    if m.delay_probability:
        out["delay_probability"] = 1.0 if p["delayed"][i] else 0.0
    if m.noisy and m.noise_probability < 1.0:
        out["noise_probability"] = 1.0 if p["noisy"][i] else 0.0
    if m.torque_limit_frac:
        out["torque_limit_factor"] = _sig(p["torque_scale"][i])
    return out


def failing_draws(result, deploy_time_s: float, count: int) -> list[dict]:
    """The `count` worst draws that fail the criterion, worst first: index, latch figures, and
    the [mismatch] table that pins that structure (pinned_table)."""
    score = draw_scores(result, deploy_time_s)
    failing = np.flatnonzero(~result.success(deploy_time_s=deploy_time_s))
    worst = failing[np.argsort(-score[failing], kind="stable")][:count]
    lat = result.latched
    return [
        {
            "index": int(i),
            "t_latch_s": float(result.t_latch_s[i]) if lat[i] else None,
            "latch_velocity_rad_s": float(result.latch_velocity_rad_s[i]) if lat[i] else None,
            "mismatch": pinned_table(result, int(i)),
        }
        for i in worst
    ]


def toml_table(table: dict) -> str:
    """A [mismatch] table as TOML lines."""
    value = lambda v: "[" + ", ".join(repr(x) for x in v) + "]" if isinstance(v, list) else repr(v)  # noqa: E731
    return "\n".join(["[mismatch]"] + [f"{k} = {value(v)}" for k, v in table.items()])


def summarize(result, deploy_time_s: float) -> dict:
    """The figures of one axis (see the module docstring) from an envs.evaluate.DrawResults."""
    n = result.latched.size
    ok = result.success(deploy_time_s=deploy_time_s)
    target = result.success(TARGET_TIME_TOL_S, TARGET_VELOCITY_RAD_S, deploy_time_s)
    lat = result.latched
    out = {
        "draws": int(n),
        "success_rate": float(ok.mean()),
        "target_rate": float(target.mean()),
        "unlatched": int((~lat).sum()),
        "worst_t_latch_s": None,
        "worst_latch_velocity_rad_s": None,
        "t_latch_range_s": None,
        "latch_velocity_range_rad_s": None,
    }
    if lat.any():
        t, v = result.t_latch_s[lat], result.latch_velocity_rad_s[lat]
        out["worst_t_latch_s"] = float(t[np.argmax(np.abs(t - deploy_time_s))])
        out["worst_latch_velocity_rad_s"] = float(v.max())
        out["t_latch_range_s"] = [float(t.min()), float(t.max())]
        out["latch_velocity_range_rad_s"] = [float(v.min()), float(v.max())]
    score = draw_scores(result, deploy_time_s)
    w = int(np.argmax(score))
    out["worst_draw"] = {
        "index": w,
        "latched": bool(lat[w]),
        "t_latch_s": None if not lat[w] else float(result.t_latch_s[w]),
        "latch_velocity_rad_s": None if not lat[w] else float(result.latch_velocity_rad_s[w]),
        "phi_end_deg": float(np.degrees(result.phi_end_rad[w])),
        **{k: np.asarray(v)[w].tolist() for k, v in result.parameters.items()},
    }
    return out


def run_axes(
    make_controller, case, axes: dict, draws: int, seed: int, geometry, device="cpu", log=print, failing: int = 0
) -> dict:
    """{axis: summary} for each axis of `axes` ({name: envs.mismatch.Mismatch}, axis_mismatch's);
    `make_controller()` gives a fresh controller per axis;
    `failing` > 0: each summary's "failing_draws" (failing_draws), printed as [mismatch] tables."""
    from envs.evaluate import evaluate_draws

    out = {}
    for name, m in axes.items():
        res = evaluate_draws(make_controller(), case, m, draws=draws, seed=seed, device=device, geometry=geometry)
        out[name] = {"ranges": m.as_dict(), **summarize(res, geometry.deploy_time_s)}
        if log:
            log(format_row(name, out[name]))
        if failing > 0:
            out[name]["failing_draws"] = failing_draws(res, geometry.deploy_time_s, failing)
            for d in out[name]["failing_draws"] if log else ():
                t = (
                    "never"
                    if d["t_latch_s"] is None
                    else f"{d['t_latch_s']:.3f} s at {d['latch_velocity_rad_s']:.4f} rad/s"
                )
                log(f"# {name} draw {d['index']}: {t}\n{toml_table(d['mismatch'])}")
    return out


HEADER = (
    f"{'axis':<15} {'success':>8} {'target':>7} {'unlatched':>9} {'worst t_latch s':>15} {'worst v_latch rad/s':>19}"
)


def format_row(name: str, s: dict) -> str:
    t = "-" if s["worst_t_latch_s"] is None else f"{s['worst_t_latch_s']:.3f}"
    v = "-" if s["worst_latch_velocity_rad_s"] is None else f"{s['worst_latch_velocity_rad_s']:.4f}"
    return (
        f"{name:<15} {100 * s['success_rate']:>7.1f}% {100 * s['target_rate']:>6.1f}% {s['unlatched']:>9d} "
        f"{t:>15} {v:>19}"
    )


def parse_tracking_gains(text, baseline):
    """--tracking-gains OMEGA,ZETA: two positive numbers, for a tracking baseline only (None: the default)."""
    if text is None:
        return None
    if baseline not in ("tracking-true", "tracking-nominal"):
        raise UsageError(
            "--tracking-gains sets a tracking baseline's gains (--baseline tracking-true or tracking-nominal)"
        )
    try:
        omega, zeta = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--tracking-gains must be OMEGA,ZETA (two numbers), got {text!r}") from None
    if not (0.0 < omega < 1e3 and 0.0 < zeta < 1e2):
        raise UsageError(f"--tracking-gains: omega and zeta must be > 0 (omega < 1000, zeta < 100), got {text!r}")
    return omega, zeta


def machine() -> str:
    return f"{platform.node()} ({platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()})"


def main_robustness(args) -> None:
    """truss-eval with --mismatch or --baseline (train/commands/truss_eval.py hands over here)."""
    from envs.controllers.section_baselines import BASELINES  # no torch: the flags are checked first

    if args.baseline is not None and args.policy is not None:
        raise UsageError("give --policy or --baseline, not both")
    if args.baseline is None and args.policy is None:
        raise UsageError("--policy or --baseline is required")
    if args.baseline is not None and args.baseline not in BASELINES:
        raise UsageError(f"--baseline: unknown baseline {args.baseline!r} (known: {', '.join(BASELINES)})")
    if args.structure != "section":
        raise UsageError("--mismatch and --baseline evaluate the section only (--structure section)")
    names = parse_axes(args.mismatch or "axes")
    if isinstance(args.draws, bool) or args.draws < 1:
        raise UsageError(f"--draws must be >= 1, got {args.draws}")
    if isinstance(args.failing, bool) or args.failing < 0:
        raise UsageError(f"--failing must be >= 0, got {args.failing}")
    from train.ppo.memory import check_evaluation_memory

    check_evaluation_memory(args.draws, 1, 1, f"--draws {args.draws} (one env each, per axis)")
    gains = parse_tracking_gains(args.tracking_gains, args.baseline)
    if args.json:
        check_writable(args.json, "--json")
    for name in names:
        if name.endswith(".toml") and not Path(name).is_file():
            raise UsageError(f"--mismatch: config file not found: {name}")
    if args.policy is not None and not Path(args.policy).is_file():
        raise UsageError(f"--policy file not found: {args.policy}")
    check_device(args.device)  # and Warp initialized without its CUDA-driver line
    from envs.controllers.section_baselines import PolicyController, make_controller
    from kernels.geometry import load_section

    axes = {name: axis_mismatch(name) for name in names}  # before the policy loads
    g = load_section()
    if args.baseline is not None:
        from envs.cases import load_case

        case = load_case(3)
        make = lambda: make_controller(args.baseline, g, args.open_loop_csv, gains)  # noqa: E731
        make()  # a missing or bad schedule fails here
        factory = make
        label = f"baseline {args.baseline}" + (
            "" if gains is None else f" (omega {gains[0]:g} rad/s, zeta {gains[1]:g})"
        )
    else:
        from train.policy_io import check_section_inputs, load_policy, policy_case

        module, meta = load_policy(args.policy, args.device)
        check_section_inputs(meta, "--policy")
        case = policy_case(meta, Path(args.policy).with_name("policy.json"))
        factory = lambda: PolicyController(module, meta["inputs"], g.u_max_nm)  # noqa: E731
        label = f"policy {args.policy}"
    from envs.mismatch import check_friction_draws
    from kernels.configfile import ConfigError

    for name, m in axes.items():  # the case's friction where the axis draws none, times its hinge factors
        try:
            check_friction_draws(m, [case.friction_nms], f"--mismatch {name}: the friction")
        except ConfigError as err:
            raise UsageError(str(err)) from None
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    print(f"{label}: {args.draws} draws per axis, seed {args.seed}; {machine()}, {date}")
    print(HEADER)
    results = run_axes(factory, case, axes, args.draws, args.seed, g, device=args.device, failing=args.failing)
    if args.json:
        with atomic_write(args.json) as f:
            json.dump(
                {
                    "controller": label,
                    "draws": args.draws,
                    "seed": args.seed,
                    "machine": machine(),
                    "date": date,
                    "axes": results,
                },
                f,
                indent=1,
            )
        print(f"json: {args.json}")
