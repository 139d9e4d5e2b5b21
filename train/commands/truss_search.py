"""truss-search: the best open-loop motor-tension profiles of a ring design (what it can achieve).

    truss-search --csv BEST.csv --json SUMMARY.json [--plots DIR] [--sections N] [--ring-file F]
                 [--friction-nms C] [--deadline-s 10] [--episode-s T] [--knots 16]
                 [--profiles per-motor|shared] [--generations 300] [--popsize P] [--ensemble 4]
                 [--friction-spread 0.05] [--hinge-scatter 0] [--reduce worst|mean]
                 [--eval-rings 0] [--shortest-deadline LO,HI] [--device cpu] [--dtype float32]

A profile is piecewise linear in time through `--knots` values per motor at equally spaced
times from 0 to the episode's end (t_d + 5 s by default), each tension in [0, T_max]; with
`--profiles shared` every motor follows one profile. CMA-ES (the `cma` package) searches the
knot values. A population member is evaluated on an ensemble of rings: the nominal friction and
`--ensemble - 1` draws (friction per ring uniform within +-`--friction-spread` of the nominal,
times a factor per hinge uniform within +-`--hinge-scatter`; with `--mu-spread` the real cable's
mu_p per ring within +-that share of the ring file's), fixed for the whole search, so that
every generation compares profiles on the same rings. The whole population's rings run in one
batched kernel launch per control step (`kernels.ring`, num_rings = popsize x ensemble).

Score of a section (lower is better; the paper's criterion is score <= 1): latched,
max(|t_latch - t_d| / 0.5 s, v_latch / 0.1 rad/s); not latched, UNLATCHED_SCORE plus
UNLATCHED_SLOPE times how far it stopped short of straight [rad]. A ring's score is its worst
section's; its objective adds MEAN_WEIGHT times the mean section score (so that all sections
pull on the search, not the worst one alone). A member's objective is the worst (or mean) over
its ensemble. Success: every section of every ensemble ring, and of the nominal ring in float64,
has score <= 1.

Outputs, written when the search ends or on Ctrl-C (the best profile so far):
- BEST.csv: the tension in force over every control step, one row per step start and a last
  row ending the schedule; header t_s,tension_n when there is one profile (one motor, or
  --profiles shared), with several t_s,tension_0_n,..,tension_<M-1>_n. `truss-rollout
  --structure ring --tension-csv BEST.csv` replays either (with the same --ring-file, --sections
  and --friction-nms: the summary's "replay" is that command).
- SUMMARY.json: the best profile's figures at the nominal friction as `truss-rollout` replays it
  (float64) and in the search's precision, over the ensemble, and with --eval-rings R over R
  fresh random rings; the objective's history, generations, evaluations, wall clock.
- --plots DIR: phi_k(t) per section and per-section latch times and velocities (nominal, float64),
  the tension profile(s) and the objective per generation.

--shortest-deadline LO,HI bisects t_d in [LO, HI] to --deadline-tol-s, running the search at
each t_d (episode t_d + 5 s), for the shortest t_d whose best profile succeeds; the outputs then
hold the best profile at that t_d (or at HI if none succeeds) and the JSON every t_d tried.

Warp, the kernels and matplotlib are imported where used: the flags are checked, and a bad
one refused, before they load.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import time
from pathlib import Path

import numpy as np

from envs.controllers.ring_search import (
    MAX_KNOTS,
    MEAN_WEIGHT,
    TAIL_S,
    UNLATCHED_SLOPE,
    Rings,
    SearchResult,
    SearchSettings,
    batch_figures,
    bisect_deadline,
    csv_rows,
    ensemble_summary,
    replay_nominal,
    ring_draws,
    run_search,
)
from envs.score import SUCCESS_TIME_TOL_S as TIME_TOL_S  # the paper's success criterion
from envs.score import UNLATCHED_SCORE
from kernels.configfile import RING_FILE
from kernels.geometry import SECTION_FILE, load_section
from train.cli import (
    UsageError,
    atomic_write,
    check_device,
    check_device_name,
    check_distinct,
    check_flags_apply,
    check_writable,
    claim_outputs,
    default_input,
    parse_float_list,
    run_main,
)
from train.schedule import MAX_ROLLOUT_S, MAX_SECTIONS, tension_columns

SEED_MAX = 2**32 - 1 - 10**6  # numpy's seeds, less the fresh rings' offset (--eval-rings: seed + 10^6)


def write_profile_csv(path: Path, res: SearchResult) -> None:
    times, tension = csv_rows(res)
    tension = tension.reshape(times.size, -1)
    with atomic_write(path) as f:
        f.write(",".join(tension_columns(tension.shape[1])) + "\n")
        for t, row in zip(times, tension):
            # a tension's 17 digits: the replay reads exactly the float64 the search ran
            f.write(f"{t:.10g}," + ",".join(repr(float(v)) for v in row) + "\n")


# --- plots -----------------------------------------------------------------------------------
def plot_search(res: SearchResult, nominal: dict, friction_nms: float, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from envs.evaluate import Deployment  # deferred with matplotlib: the search itself runs without torch
    from train.structures.ring_eval import plot_ring

    r = nominal["rollout"]
    steps = r["t_s"].size - 1
    d = Deployment(
        friction_nms,
        r["t_latch_s"],
        np.abs(r["phidot_latch_rad_s"]),
        r["latch_group"],
        0.0,
        r["t_s"],
        r["phi_rad"],
        r["phidot_rad_s"],
        res.space.command(res.best_x[None])[0][:steps],
        r["tension_n"][:steps],
        np.zeros(steps),
        math.nan,
        nominal["figures"]["success"],
    )
    written = plot_ring({"best open-loop profile": [d]}, out_dir, res.deadline_s)

    fig, (ax_m, ax_s) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    times, _ = csv_rows(res)
    tension = res.space.tension_n(res.best_x)
    for m in range(tension.shape[1]):
        ax_m.step(times[:-1], tension[:, m], where="post", lw=1.0, label=f"motor {m}")
    for j, (tk, xk) in enumerate(zip(res.space.knot_times_s, res.best_x.reshape(res.space.profiles, -1).T)):
        ax_m.plot(
            [tk] * xk.size, np.clip(xk, 0, 1) * res.space.tension_max_n, "k.", ms=4, label="knots" if j == 0 else None
        )
    ax_m.set_ylabel("motor tension [N]")
    ax_m.legend(fontsize=7)
    n = r["tension_n"].shape[1]
    colors = plt.cm.viridis(np.linspace(0, 1, n))
    for k in range(n):
        ax_s.plot(r["t_s"][:steps], r["tension_n"][:steps, k], color=colors[k], lw=0.8)
    ax_s.set_ylabel("tension at section k [N]")
    ax_s.set_xlabel("t [s] (colour: section 0 dark .. N-1 light)")
    for ax in (ax_m, ax_s):
        ax.axvline(res.deadline_s, color="k", lw=0.8, ls="--")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = out_dir / "ring_search_tension.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)

    if res.history:
        h = np.asarray(res.history)
        fig, ax = plt.subplots(figsize=(7, 4))
        ax.semilogy(h[:, 0], h[:, 1], label="best so far")
        ax.semilogy(h[:, 0], h[:, 3], lw=0.7, label="generation's median")
        ax.axhline(1.0 + MEAN_WEIGHT, color="k", lw=0.8, ls="--", label="every section at score 1")
        ax.set_xlabel("generation")
        ax.set_ylabel("objective")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / "ring_search_history.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


# --- the command -----------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="truss-search", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--csv", required=True, help="best profile, t_s,tension_n (truss-rollout --tension-csv)")
    p.add_argument("--json", required=True, help="summary JSON")
    p.add_argument("--plots", default=None, help="directory for the figures (PNG)")
    p.add_argument("--ring-file", default=None, help="ring design (default assets/ring.toml)")
    p.add_argument("--sections", type=int, default=None, help="number of sections (default: the ring file's)")
    p.add_argument("--friction-nms", type=float, default=None, help="nominal hinge friction [N m s]")
    p.add_argument("--deadline-s", type=float, default=None, help="t_d [s] (default: section.toml's, 10 s)")
    p.add_argument("--episode-s", type=float, default=None, help=f"episode length [s] (default t_d + {TAIL_S:g} s)")
    p.add_argument("--knots", type=int, default=16, help="knots per profile (>= 2)")
    p.add_argument("--profiles", choices=("per-motor", "shared"), default="per-motor")
    p.add_argument("--generations", type=int, default=300)
    p.add_argument("--popsize", type=int, default=None, help="profiles per generation (default CMA-ES's 4 + 3 ln dim)")
    p.add_argument("--sigma0", type=float, default=0.02, help="initial CMA-ES step, in units of T_max")
    p.add_argument("--ensemble", type=int, default=4, help="rings per profile: the nominal and E - 1 draws")
    p.add_argument("--friction-spread", type=float, default=0.05, help="per-ring friction draw: +-this share")
    p.add_argument("--hinge-scatter", type=float, default=0.0, help="per-hinge friction factor: +-this share")
    p.add_argument(
        "--mu-spread", type=float, default=0.0, help="per-ring real cable mu_p: +-this share of the ring file's"
    )
    p.add_argument("--reduce", choices=("worst", "mean"), default="worst", help="over a profile's ensemble")
    p.add_argument("--eval-rings", type=int, default=0, help="also evaluate the best profile on R fresh random rings")
    p.add_argument("--shortest-deadline", default=None, metavar="LO,HI", help="bisect t_d in [LO, HI]")
    p.add_argument("--deadline-tol-s", type=float, default=0.5, help="bisection tolerance [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--print-every", type=int, default=10, help="one progress line per N generations (0: none)")
    p.add_argument("--device", default="cpu", help="Warp device: cpu or cuda[:N]")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    return p


# one deadline, or the bisection for the shortest: the flags only one of them reads
_READS = {"search": {"deadline_s"}, "bisection": {"shortest_deadline", "deadline_tol_s"}}
_MODE_NAMES = {"search": "a search at one deadline", "bisection": "--shortest-deadline"}


def _check(args, geometry) -> None:
    """The flags on their own and with the section file (no ring file, no Warp yet)."""

    def need(ok, msg):
        if not ok:
            raise UsageError(msg)

    fin = lambda v: v is not None and math.isfinite(v)  # noqa: E731
    need(
        args.sections is None or 3 <= args.sections <= MAX_SECTIONS,
        f"--sections must lie in [3, {MAX_SECTIONS}], got {args.sections}",
    )
    need(2 <= args.knots <= MAX_KNOTS, f"--knots must lie in [2, {MAX_KNOTS}], got {args.knots}")
    need(args.generations >= 1, f"--generations must be >= 1, got {args.generations}")
    need(args.popsize is None or args.popsize >= 2, f"--popsize must be >= 2, got {args.popsize}")
    need(args.ensemble >= 1, f"--ensemble must be >= 1, got {args.ensemble}")
    need(args.eval_rings >= 0, f"--eval-rings must be >= 0, got {args.eval_rings}")
    need(args.print_every >= 0, f"--print-every must be >= 0, got {args.print_every}")
    need(0 <= args.seed <= SEED_MAX, f"--seed must lie in [0, {SEED_MAX}], got {args.seed}")
    need(fin(args.sigma0) and 0 < args.sigma0 <= 1, f"--sigma0 must lie in (0, 1], got {args.sigma0!r}")
    for name in ("friction_spread", "hinge_scatter", "mu_spread"):
        v = getattr(args, name)
        need(fin(v) and 0 <= v < 1, f"--{name.replace('_', '-')} must lie in [0, 1), got {v!r}")
    need(
        args.friction_nms is None or (fin(args.friction_nms) and args.friction_nms >= 0),
        f"--friction-nms must be finite and >= 0, got {args.friction_nms!r}",
    )
    need(
        fin(args.deadline_tol_s) and args.deadline_tol_s > 0,
        f"--deadline-tol-s must be > 0, got {args.deadline_tol_s!r}",
    )
    for td in args.deadlines:
        need(fin(td) and td > TIME_TOL_S, f"t_d must be > {TIME_TOL_S:g} s, got {td!r}")
        ep = td + TAIL_S if args.episode_s is None else args.episode_s
        need(
            fin(ep) and td + TIME_TOL_S <= ep <= MAX_ROLLOUT_S,
            f"--episode-s must lie in [t_d + {TIME_TOL_S:g}, {MAX_ROLLOUT_S:g}] s, got {ep!r} (t_d {td:g} s)",
        )
        need(ep >= 2 * geometry.control_dt_s, f"--episode-s must hold two control steps, got {ep!r}")


def _check_design(args, geometry, params) -> None:
    """The ring the search runs on (--ring-file with --sections) and every ring it draws, against
    the integrator's bounds (kernels.bounds): the stiffest hinge a draw can give, whether the
    friction is the flag's or the ring file's, and the real cable's mu_p."""
    from kernels.bounds import check_capstan_mu
    from kernels.ring import check_braking, check_design

    ring_file = args.ring_file or RING_FILE
    if args.sections is not None:
        try:  # RingParams' own checks (the motors must divide the sections), the design's on its section
            params = dataclasses.replace(params, sections=args.sections)
            check_design(params, geometry, f"--sections {args.sections} with {ring_file}")
        except ValueError as err:
            raise UsageError(
                f"--sections {args.sections} with {ring_file}: {err}" if "--sections" not in str(err) else str(err)
            ) from None
    nominal = params.friction_nms if args.friction_nms is None else args.friction_nms
    where = "--friction-nms" if args.friction_nms is not None else f"{ring_file} hinges.friction_nms"
    highest = nominal * (1 + args.friction_spread) * (1 + args.hinge_scatter)
    try:
        check_braking(params, geometry, highest, f"{where} times (1 + --friction-spread) (1 + --hinge-scatter)")
        check_capstan_mu(
            params.capstan_mu * (1 + args.mu_spread), f"{ring_file} cable.capstan_mu times (1 + --mu-spread)"
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    return params


# Host bytes per ring of a generation's batch (peak RSS of 24-section searches, popsize 1024 to 4096:
# 9.1 kB a ring at 300 steps and one motor): its tension table and the copies made of it per
# step and motor (kernels.ring, RingBatch.run), and its per-section state.
BYTES_PER_RING_STEP_MOTOR = 32
BYTES_PER_RING_SECTION = 64


def check_search_memory(args, params, geometry) -> None:
    """Refuse, before allocating, a search whose rings (popsize x ensemble per generation, the
    fresh --eval-rings) and CMA-ES state (its covariance: dim^2, the population: popsize x dim)
    cannot fit in the memory available (train.ppo.memory.check_fits)."""
    from train.ppo.memory import check_fits

    dim = (1 if args.profiles == "shared" else params.num_motors) * args.knots
    popsize = args.popsize or 4 + int(3 * math.log(dim))
    episode = max(args.deadlines) + TAIL_S if args.episode_s is None else args.episode_s
    steps = int(episode / geometry.control_dt_s) + 1
    per_ring = BYTES_PER_RING_STEP_MOTOR * steps * params.num_motors + BYTES_PER_RING_SECTION * params.sections
    rings = popsize * args.ensemble + args.eval_rings + 1
    need = rings * per_ring + 8 * (4 * dim * dim + 4 * popsize * dim)
    check_fits(
        need,
        "cpu",  # the batch's tables are built on the host whatever --device is
        f"--popsize {popsize} x --ensemble {args.ensemble} rings of {params.sections} sections"
        f"{f' and --eval-rings {args.eval_rings}' if args.eval_rings else ''}, {dim} knot values (--knots x motors)",
    )


def _settings(args, deadline_s: float, dim: int) -> SearchSettings:
    popsize = args.popsize or 4 + int(3 * math.log(dim))
    return SearchSettings(
        deadline_s,
        deadline_s + TAIL_S if args.episode_s is None else args.episode_s,
        args.knots,
        args.profiles == "shared",
        args.generations,
        popsize,
        args.sigma0,
        args.reduce,
        args.seed,
        args.print_every,
    )


def _body(argv):
    parser = _parser()
    args = parser.parse_args(argv)
    mode = "search" if args.shortest_deadline is None else "bisection"
    check_flags_apply(parser, args, _READS, mode, _MODE_NAMES)
    csv_path = check_writable(args.csv, "--csv")
    json_path = check_writable(args.json, "--json")
    if args.plots:
        plots = Path(args.plots)
        if plots.exists() and not plots.is_dir():
            raise UsageError(f"--plots is not a directory: {plots}")
        check_writable(plots / "x.png" if plots.is_dir() else plots, "--plots")
    check_distinct(
        {"--csv": csv_path, "--json": json_path, "--plots": args.plots},
        {**default_input("--ring-file", args.ring_file, RING_FILE), "the section file": SECTION_FILE},
    )
    if args.ring_file is not None and not Path(args.ring_file).is_file():
        raise UsageError(f"--ring-file not found: {args.ring_file}")
    geometry = load_section()
    if args.shortest_deadline is not None:
        lohi = parse_float_list(args.shortest_deadline, "--shortest-deadline")
        if len(lohi) != 2 or not lohi[0] < lohi[1]:
            raise UsageError(f"--shortest-deadline must be LO,HI with LO < HI, got {args.shortest_deadline!r}")
        args.deadlines = lohi
    else:
        args.deadlines = [geometry.deploy_time_s if args.deadline_s is None else args.deadline_s]
    _check(args, geometry)
    check_device_name(args.device)
    from kernels.ring import load_ring  # Warp: after every flag was checked

    params = _check_design(args, geometry, load_ring(args.ring_file or RING_FILE))
    check_search_memory(args, params, geometry)
    args.device = check_device(args.device, need_torch=False)  # Warp initialized without its CUDA-driver line
    with claim_outputs({"--csv": csv_path, "--json": json_path}, "truss-search"):
        return _search(args, geometry, params, csv_path, json_path)


def _search(args, geometry, params, csv_path, json_path):
    import warp as wp

    dtype = wp.float32 if args.dtype == "float32" else wp.float64
    friction = params.friction_nms if args.friction_nms is None else args.friction_nms
    rng = np.random.default_rng(args.seed)
    draws = ring_draws(
        friction,
        args.ensemble,
        args.friction_spread,
        args.hinge_scatter,
        params.capstan_mu,
        args.mu_spread,
        params.sections,
        rng,
    )
    eval_draws = None
    if args.eval_rings:  # fresh rings, the nominal friction spread and scattered as in the search
        fresh = ring_draws(
            friction,
            args.eval_rings + 1,
            args.friction_spread,
            args.hinge_scatter,
            params.capstan_mu,
            args.mu_spread,
            params.sections,
            np.random.default_rng(args.seed + 10**6),
        )
        eval_draws = Rings(fresh.friction_nms[1:], None if fresh.capstan_mu is None else fresh.capstan_mu[1:])
    profiles = 1 if args.profiles == "shared" else params.num_motors
    dim = profiles * args.knots
    start = time.perf_counter()
    doc = {
        "command": "truss-search",
        "sections": params.sections,
        "ring_file": str(args.ring_file or RING_FILE),
        "design": {k: (float(v) if isinstance(v, float) else v) for k, v in dataclasses.asdict(params).items()},
        "num_motors": params.num_motors,
        "friction_nms": friction,
        "dtype": args.dtype,
        "device": args.device,
        "settings": {k: v for k, v in vars(args).items() if k not in ("csv", "json", "plots")},
        "objective": {
            "section_score": "latched: max(|t_latch - t_d| / 0.5 s, v_latch / 0.1 rad/s); "
            f"unlatched: {UNLATCHED_SCORE:g} + {UNLATCHED_SLOPE:g} (phi_latch - phi_end) "
            "[rad]; success: every section <= 1",
            "ring_objective": f"max section score + {MEAN_WEIGHT:g} mean section score",
            "ensemble": args.reduce,
        },
        "ensemble_friction_nms_mean_per_ring": [float(x) for x in draws.friction_nms.mean(axis=(1, 2))],
    }

    def finish(res: SearchResult, extra: dict) -> None:
        """Verify the best profile and write CSV, JSON, plots (all built before anything is written)."""
        nominal = replay_nominal(geometry, params, res, friction, args.device)
        ens = ensemble_summary(batch_figures(geometry, params, res, draws, dtype, args.device), draws)
        success = bool(nominal["figures"]["success"] and ens["rings_succeeding"] == ens["rings"])
        design = "" if args.ring_file is None else f"--ring-file {shlex.quote(str(args.ring_file))} "
        replay = (
            f"truss-rollout --structure ring {design}--sections {params.sections} --friction-nms {friction:.10g} "
            f"--tension-csv {shlex.quote(str(csv_path))} --out ROLLOUT.csv"
        )
        summary = {
            **doc,
            **extra,
            "deadline_s": res.deadline_s,
            "episode_s": res.episode_s,
            "knots": res.space.knots,
            "profiles": res.space.profiles,
            "knot_times_s": res.space.knot_times_s.tolist(),
            "best_knots_n": (np.clip(res.best_x, 0, 1) * params.tension_max_n).reshape(res.space.profiles, -1).tolist(),
            "success": success,
            "best_objective": res.best_objective,
            "initial_objective": res.initial_objective,
            "initial_guess": res.initial_guess,
            "generations": res.generations,
            "evaluations": res.evaluations,
            "ring_episodes": res.ring_episodes,
            "popsize": res.popsize,
            "ensemble_rings": draws.count,
            "stop": res.stop,
            "search_wall_s": res.wall_s,
            "s_per_generation": res.generations_s / max(res.generations, 1),
            "nominal_float64": nominal["figures"],
            "nominal_search_precision": ens["per_ring"][0],
            "ensemble": ens,
            "replay": replay,
            "history": res.history,
        }
        if eval_draws is not None:
            summary["eval_rings"] = ensemble_summary(
                batch_figures(geometry, params, res, eval_draws, dtype, args.device), eval_draws
            )
        summary["wall_s"] = time.perf_counter() - start
        write_profile_csv(csv_path, res)
        with atomic_write(json_path) as f:
            json.dump(summary, f, indent=1, default=float)
        n = nominal["figures"]
        print(
            f"best profile (t_d {res.deadline_s:g} s), nominal friction, float64: {n['sections_latched']}/"
            f"{n['sections']} latched, {_fmt(n['first_latch_s'])}-{_fmt(n['last_latch_s'])} s, worst v "
            f"{_fmt(n['worst_latch_velocity_rad_s'], '.4f')} rad/s, score {n['score']:.4g}; ensemble "
            f"{ens['rings_succeeding']}/{ens['rings']} rings succeed, worst v "
            f"{_fmt(ens['worst_latch_velocity_rad_s'], '.4f')} rad/s, last latch {_fmt(ens['last_latch_s'])} s"
        )
        if eval_draws is not None:
            e = summary["eval_rings"]
            print(
                f"{e['rings']} fresh rings: {e['rings_succeeding']} succeed, worst v "
                f"{_fmt(e['worst_latch_velocity_rad_s'], '.4f')} rad/s "
                f"(median {_fmt(e['median_worst_latch_velocity_rad_s'], '.4f')}), "
                f"last latch {_fmt(e['last_latch_s'])} s"
            )
        print(f"wrote {csv_path}, {json_path}; replay: {replay}")
        if args.plots:
            written = plot_search(res, nominal, friction, Path(args.plots))
            print("plots: " + ", ".join(str(p) for p in written))
        if res.stop == "interrupted":  # the outputs written, the command ends as the signal says (130, 143)
            raise res.interruption or KeyboardInterrupt()

    if args.shortest_deadline is None:
        res = run_search(geometry, params, draws, _settings(args, args.deadlines[0], dim), dtype, args.device)
        return finish(res, {"mode": "search"})
    # bisection: HI first (if it fails there is nothing to bisect), then halves of [LO, HI]
    lo, hi = args.deadlines
    tried, results = [], {}

    def attempt(td, warm):
        r = run_search(geometry, params, draws, _settings(args, td, dim), dtype, args.device, warm_start=warm)
        if r.stop == "interrupted":
            return r, None
        nominal = replay_nominal(geometry, params, r, friction, args.device)["figures"]
        ens = ensemble_summary(batch_figures(geometry, params, r, draws, dtype, args.device), draws)
        ok = bool(nominal["success"] and ens["rings_succeeding"] == ens["rings"])
        tried.append(
            {
                "deadline_s": td,
                "success": ok,
                "best_objective": r.best_objective,
                "generations": r.generations,
                "nominal_score": nominal["score"],
                "nominal_last_latch_s": nominal["last_latch_s"],
                "nominal_worst_latch_velocity_rad_s": nominal["worst_latch_velocity_rad_s"],
                "ensemble_worst_score": ens["worst_score"],
                "search_wall_s": r.wall_s,
            }
        )
        print(
            f"t_d {td:g} s: {'met' if ok else 'not met'} (nominal score {nominal['score']:.4g}, ensemble worst "
            f"{ens['worst_score']:.4g})"
        )
        results[td] = r
        return r, ok

    best_ok, r = bisect_deadline(attempt, lo, hi, args.deadline_tol_s)
    interrupted = r.stop == "interrupted"
    chosen = results.get(best_ok) or results.get(args.deadlines[1]) or r
    if interrupted:
        chosen.stop, chosen.interruption = "interrupted", r.interruption
    return finish(
        chosen,
        {
            "mode": "shortest-deadline",
            "shortest_deadline_s": best_ok,
            "deadline_range_s": args.deadlines,
            "deadlines_tried": tried,
        },
    )


def _fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def main(argv=None) -> int:
    return run_main(_body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
