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
import functools
import json
import math
import shlex
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from envs.score import SUCCESS_TIME_TOL_S as TIME_TOL_S  # the paper's success criterion
from envs.score import UNLATCHED_SCORE, latched_scores
from train.cli import UsageError, atomic_write, check_flags_apply, check_writable, parse_float_list, run_main
from train.schedule import MAX_ROLLOUT_S, MAX_SECTIONS, tension_columns

UNLATCHED_SLOPE = 100.0  # per rad short of straight: a gradient toward latching
MEAN_WEIGHT = 0.1
TAIL_S = 5.0  # default episode: t_d + 5 s
INITIAL_LEVELS = (0.005, 0.5)  # constant-tension candidates for the first guess, times T_max
MAX_KNOTS = 512


# --- profiles ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProfileSpace:
    """Knot values x (flat, normalized by T_max) <-> the tension per control step (steps, motors)."""

    knots: int
    motors: int
    shared: bool
    episode_s: float
    control_dt_s: float
    tension_max_n: float

    @property
    def profiles(self) -> int:
        return 1 if self.shared else self.motors

    @property
    def dim(self) -> int:
        return self.profiles * self.knots

    @property
    def steps(self) -> int:
        return int(math.floor(self.episode_s / self.control_dt_s + 1e-9))

    @property
    def knot_times_s(self) -> np.ndarray:
        return np.linspace(0.0, self.episode_s, self.knots)

    def step_starts_s(self) -> np.ndarray:
        return np.arange(self.steps) * self.control_dt_s

    def command(self, x) -> np.ndarray:
        """Normalized command a = T / T_max per step: x (members, dim) -> (members, steps, motors)."""
        x = np.clip(np.asarray(x, dtype=np.float64).reshape(-1, self.profiles, self.knots), 0.0, 1.0)
        a = np.einsum("sk,mpk->msp", _interp_weights(self), x)
        if self.shared:
            a = np.repeat(a, self.motors, axis=2)
        return a

    def tension_n(self, x) -> np.ndarray:
        """One member's tension per step (steps, motors) [N]."""
        return self.command(np.asarray(x)[None])[0] * self.tension_max_n


@functools.cache
def _interp_weights(space: ProfileSpace) -> np.ndarray:
    """(steps, knots): linear interpolation through the knots at every step's start."""
    eye = np.eye(space.knots)
    t = space.step_starts_s()
    return np.stack([np.interp(t, space.knot_times_s, eye[j]) for j in range(space.knots)], axis=1)


# --- scores ----------------------------------------------------------------------------------
def section_scores(latched, t_latch_s, v_latch_rad_s, phi_end_rad, phi_latch_rad, deadline_s):
    """Per-section score (..., N): <= 1 exactly when the section meets the criterion. Latched:
    envs.score.latched_scores (cost 3); not latched: UNLATCHED_SCORE plus UNLATCHED_SLOPE per rad
    short of phi_latch, per section (a gradient toward latching for the search)."""
    t = np.where(latched, t_latch_s, deadline_s)
    v = np.where(latched, np.abs(v_latch_rad_s), 0.0)
    ok = latched_scores(t, v, 3, deadline_s)
    short = np.maximum(phi_latch_rad - phi_end_rad, 0.0)
    return np.where(latched, ok, UNLATCHED_SCORE + UNLATCHED_SLOPE * short)


def ring_objective(scores: np.ndarray) -> np.ndarray:
    """(..., N) section scores -> (...) objective: worst section plus MEAN_WEIGHT times the mean."""
    return scores.max(axis=-1) + MEAN_WEIGHT * scores.mean(axis=-1)


def ring_figures(t_latch_s, v_latch_rad_s, scores, tension_n, motor_work_j) -> dict:
    """The ring's figures from one ring's per-section arrays (NaN where unlatched)."""
    lat = np.isfinite(t_latch_s)
    col = lambda a: [None if not math.isfinite(float(x)) else float(x) for x in a]  # noqa: E731
    out = {
        "sections_latched": int(lat.sum()),
        "sections": int(lat.size),
        "latched": bool(lat.all()),
        "success": bool(np.all(scores <= 1.0)),
        "score": float(scores.max()),
        "objective": float(ring_objective(scores)),
        "first_latch_s": None,
        "last_latch_s": None,
        "latch_time_spread_s": None,
        "worst_latch_velocity_rad_s": None,
        "worst_section": None,
        "max_latch_time_error_s": None,
        "peak_tension_n": float(np.max(tension_n)),
        "motor_energy_j": float(motor_work_j),
        "t_latch_s": col(t_latch_s),
        "latch_velocity_rad_s": col(v_latch_rad_s),
    }
    if lat.any():
        t, v = t_latch_s[lat], np.abs(v_latch_rad_s[lat])
        out.update(
            first_latch_s=float(t.min()),
            last_latch_s=float(t.max()),
            latch_time_spread_s=float(np.ptp(t)),
            worst_latch_velocity_rad_s=float(v.max()),
            worst_section=int(np.flatnonzero(lat)[np.argmax(v)]),
        )
    return out


# --- the batched evaluation ------------------------------------------------------------------
@dataclass
class Rings:
    """An ensemble: friction per hinge (E, N, 3) [N m s]; the real cable's mu_p per ring (E,),
    or None for the ring file's."""

    friction_nms: np.ndarray
    capstan_mu: np.ndarray | None = None

    @property
    def count(self) -> int:
        return self.friction_nms.shape[0]


def ring_draws(
    nominal_nms: float,
    rings: int,
    spread: float,
    scatter: float,
    mu_nominal: float,
    mu_spread: float,
    sections: int,
    rng: np.random.Generator,
) -> Rings:
    """Ring 0 the nominal, the others drawn: friction per ring uniform within +-spread of the
    nominal times a factor per hinge within +-scatter; mu_p per ring within +-mu_spread."""
    friction = np.full((rings, sections, 3), float(nominal_nms))
    mu = np.full(rings, float(mu_nominal))
    if rings > 1:
        ring = nominal_nms * rng.uniform(1.0 - spread, 1.0 + spread, size=(rings - 1, 1, 1))
        friction[1:] = ring * rng.uniform(1.0 - scatter, 1.0 + scatter, size=(rings - 1, sections, 3))
        mu[1:] = mu_nominal * rng.uniform(1.0 - mu_spread, 1.0 + mu_spread, size=rings - 1)
    return Rings(friction, mu if mu_spread > 0 else None)


class RingBatch:
    """`members` profiles, each on the same E rings: one kernel launch per control step for all."""

    def __init__(self, geometry, params, space: ProfileSpace, rings: Rings, members: int, dtype, device: str):
        import warp as wp

        from kernels import ring

        self.ring = ring
        self.wp = wp
        self.geometry, self.params, self.space = geometry, params, space
        self.members, self.ensemble = members, rings.count
        r = members * self.ensemble
        mu = {} if rings.capstan_mu is None else {"capstan_mu": np.tile(rings.capstan_mu, members)}
        self.model = ring.make_ring_model(
            geometry, params, r, np.tile(rings.friction_nms, (members, 1, 1)), dtype=dtype, device=device, **mu
        )
        self.state = ring.make_ring_state(self.model)
        self.mask = wp.ones(r, dtype=wp.int32, device=device)
        self.phi0 = wp.array(
            np.full((r, 1), geometry.phi0_rad, dtype=wp.dtype_to_numpy(dtype)), dtype=dtype, device=device
        )
        self.table = wp.zeros((space.steps, r, params.num_motors), dtype=dtype, device=device)
        # one control per step: a view of the motor-tension table, filled once per generation
        self.controls = [ring.RingControl(self.table[s]) for s in range(space.steps)]

    def run(self, x) -> dict:
        """Roll every member's profile out on its rings; arrays per ring (members * E, ...)."""
        wp, ring = self.wp, self.ring
        a = self.space.command(x)  # (members, steps, M)
        if a.shape[0] != self.members:
            raise ValueError(f"expected {self.members} profiles, got {a.shape[0]}")
        per_ring = np.repeat(a, self.ensemble, axis=0)  # (R, steps, M)
        tension = ring.tension_from_command(per_ring.transpose(1, 0, 2), self.params.tension_max_n, self.model.dtype)
        self.table.assign(np.ascontiguousarray(tension))
        ring.ring_reset(self.model, self.state, self.mask, self.phi0)
        for control in self.controls:
            ring.ring_step(self.model, self.state, control)
        wp.synchronize_device(self.model.device)
        s = self.state
        latched = s.hinge_mode.numpy() == ring.MODE_LATCHED
        return {
            "latched": latched,
            "t_latch_s": np.where(latched, s.t_latch_s.numpy(), np.nan).astype(np.float64),
            "v_latch_rad_s": np.where(latched, s.phidot_latch_rad_s.numpy(), np.nan).astype(np.float64),
            "phi_end_rad": s.phi_rad.numpy().astype(np.float64),
            "motor_work_j": s.motor_work_j.numpy().astype(np.float64),
            "peak_tension_n": per_ring.max(axis=(1, 2)) * self.params.tension_max_n,
        }

    def scores(self, out: dict, deadline_s: float) -> np.ndarray:
        return section_scores(
            out["latched"],
            out["t_latch_s"],
            out["v_latch_rad_s"],
            out["phi_end_rad"],
            self.geometry.phi_latch_rad,
            deadline_s,
        )

    def objective(self, x, deadline_s: float, reduce: str):
        """(members,) objectives, and the run's per-ring arrays and section scores."""
        out = self.run(x)
        sc = self.scores(out, deadline_s)
        per_ring = ring_objective(sc).reshape(self.members, self.ensemble)
        f = per_ring.max(axis=1) if reduce == "worst" else per_ring.mean(axis=1)
        return f, out, sc


# --- the search ------------------------------------------------------------------------------
@dataclass
class SearchSettings:
    deadline_s: float
    episode_s: float
    knots: int
    shared: bool
    generations: int
    popsize: int
    sigma0: float
    reduce: str
    seed: int
    print_every: int


@dataclass
class SearchResult:
    deadline_s: float
    episode_s: float
    space: ProfileSpace
    popsize: int
    best_x: np.ndarray
    best_objective: float
    initial_x: np.ndarray
    initial_objective: float
    generations: int = 0
    evaluations: int = 0  # profiles
    ring_episodes: int = 0
    wall_s: float = 0.0  # the whole search, kernel builds and the first guess included
    generations_s: float = 0.0  # the generations alone
    stop: str = ""
    initial_guess: str = ""  # "constant T N" or "the warm start"
    history: list = field(default_factory=list)  # [generation, best so far, generation's best, median, sigma]


def run_search(
    geometry,
    params,
    rings: Rings,
    s: SearchSettings,
    dtype,
    device: str,
    warm_start=None,
    log=functools.partial(print, flush=True),
) -> SearchResult:
    """CMA-ES over the knot values; returns the best profile seen. KeyboardInterrupt is caught:
    the result is then the best so far, with stop = "interrupted"."""
    import cma

    space = ProfileSpace(
        s.knots,
        params.num_motors,
        s.shared or params.num_motors == 1,
        s.episode_s,
        geometry.control_dt_s,
        params.tension_max_n,
    )
    batch = RingBatch(geometry, params, space, rings, s.popsize, dtype, device)
    t0 = time.perf_counter()
    # first guess: the best constant tension of popsize levels (a warm start replaces the last)
    levels = np.geomspace(*INITIAL_LEVELS, s.popsize)
    guesses = np.repeat(levels[:, None], space.dim, axis=1)
    if warm_start is not None:
        guesses[-1] = np.clip(warm_start, 0.0, 1.0)
    f0, _, _ = batch.objective(guesses, s.deadline_s, s.reduce)
    i0 = int(np.argmin(f0))
    res = SearchResult(
        s.deadline_s,
        s.episode_s,
        space,
        s.popsize,
        guesses[i0].copy(),
        float(f0[i0]),
        guesses[i0].copy(),
        float(f0[i0]),
        evaluations=s.popsize,
        ring_episodes=s.popsize * batch.ensemble,
    )
    es = cma.CMAEvolutionStrategy(
        guesses[i0],
        s.sigma0,
        {
            "popsize": s.popsize,
            "bounds": [0.0, 1.0],
            "seed": s.seed + 1,
            "verbose": -9,
            "maxiter": s.generations,
            "tolfun": 0.0,
            "tolfunhist": 0.0,
            "tolflatfitness": 10**9,
            "tolx": 1e-12,
        },
    )
    t_gen = time.perf_counter()
    res.initial_guess = (
        "the warm start"
        if warm_start is not None and i0 == s.popsize - 1
        else f"constant {guesses[i0][0] * params.tension_max_n:.4g} N"
    )
    log(
        f"t_d {s.deadline_s:g} s, episode {s.episode_s:g} s: first guess ({res.initial_guess}) "
        f"objective {res.initial_objective:.4g}; CMA-ES over {space.dim} knot values, {s.popsize} profiles x "
        f"{batch.ensemble} rings per generation"
    )
    try:
        while res.generations < s.generations:
            xs = np.asarray(es.ask())
            f, out, sc = batch.objective(xs, s.deadline_s, s.reduce)
            es.tell(list(xs), f.tolist())
            res.generations += 1
            res.evaluations += s.popsize
            res.ring_episodes += s.popsize * batch.ensemble
            j = int(np.argmin(f))
            if f[j] < res.best_objective:
                res.best_objective, res.best_x = float(f[j]), xs[j].copy()
            res.history.append([res.generations, res.best_objective, float(f[j]), float(np.median(f)), float(es.sigma)])
            if s.print_every and (res.generations % s.print_every == 0 or res.generations == s.generations):
                rings = slice(j * batch.ensemble, (j + 1) * batch.ensemble)
                lat, t = out["latched"][rings], out["t_latch_s"][rings]
                v = np.nanmax(np.abs(out["v_latch_rad_s"][rings])) if lat.any() else math.nan
                span = f"{np.nanmin(t):.2f}-{np.nanmax(t):.2f} s" if lat.any() else "-"
                el = time.perf_counter() - t_gen
                log(
                    f"gen {res.generations:>5}/{s.generations}  best {res.best_objective:10.4g}  "
                    f"this gen {f[j]:10.4g}  (its {batch.ensemble} rings: {int(lat.sum())}/{lat.size} sections "
                    f"latched, {span}, worst v {v:.3g} rad/s, "
                    f"score {float(sc[rings].max()):.3g})  sigma {es.sigma:.3g}  {el / res.generations:.3g} s/gen"
                )
            stop = es.stop()
            if stop and res.generations < s.generations:
                res.stop = "cma: " + ", ".join(f"{k}" for k in stop)
                break
        else:
            res.stop = "generations"
    except KeyboardInterrupt:
        res.stop = "interrupted"
    res.wall_s = time.perf_counter() - t0
    res.generations_s = time.perf_counter() - t_gen
    return res


# --- verification of the best profile -------------------------------------------------------
def replay_nominal(geometry, params, res: SearchResult, friction_nms: float, device: str) -> dict:
    """The best profile as truss-rollout replays it (ring_rollout, float64) from the CSV's rows."""
    from kernels.ring import ring_rollout

    times, tension = csv_rows(res)
    out = ring_rollout(geometry, params, times, tension, friction_nms=friction_nms, device=device)
    sc = section_scores(
        np.isfinite(out["t_latch_s"]),
        out["t_latch_s"],
        out["phidot_latch_rad_s"],
        out["phi_rad"][-1],
        geometry.phi_latch_rad,
        res.deadline_s,
    )
    return {
        "figures": ring_figures(out["t_latch_s"], out["phidot_latch_rad_s"], sc, tension, out["motor_work_j"]),
        "rollout": out,
    }


def batch_figures(geometry, params, res: SearchResult, rings: Rings, dtype, device: str) -> list[dict]:
    """The best profile on every ring of the ensemble, in the search's precision."""
    batch = RingBatch(geometry, params, res.space, rings, 1, dtype, device)
    out = batch.run(res.best_x[None])
    sc = batch.scores(out, res.deadline_s)
    tension = res.space.tension_n(res.best_x)
    return [
        ring_figures(out["t_latch_s"][i], out["v_latch_rad_s"][i], sc[i], tension, out["motor_work_j"][i])
        for i in range(batch.ensemble)
    ]


def ensemble_summary(rings: list[dict], drawn: Rings) -> dict:
    """Aggregates over rings, and per section the latest/earliest latch and fastest latch."""
    t = np.array([[np.nan if x is None else x for x in r["t_latch_s"]] for r in rings])
    v = np.array([[np.nan if x is None else x for x in r["latch_velocity_rad_s"]] for r in rings])

    def val(key, fn):
        known = [r[key] for r in rings if r[key] is not None]
        return float(fn(known)) if known else None

    def col(a):
        return [float(x) if math.isfinite(float(x)) else None for x in a]

    with warnings.catch_warnings():  # a section that latched in no ring: all-NaN column, None
        warnings.simplefilter("ignore", RuntimeWarning)
        per_section = {
            "earliest_latch_s": col(np.nanmin(t, axis=0)),
            "latest_latch_s": col(np.nanmax(t, axis=0)),
            "fastest_latch_rad_s": col(np.nanmax(np.abs(v), axis=0)),
            "rings_latched": [int(x) for x in np.isfinite(t).sum(axis=0)],
        }
    return {
        "rings": len(rings),
        "rings_succeeding": int(sum(r["success"] for r in rings)),
        "success_share": float(np.mean([r["success"] for r in rings])),
        "rings_all_latched": int(sum(r["latched"] for r in rings)),
        "worst_latch_velocity_rad_s": val("worst_latch_velocity_rad_s", max),
        "median_worst_latch_velocity_rad_s": val("worst_latch_velocity_rad_s", np.median),
        "first_latch_s": val("first_latch_s", min),
        "last_latch_s": val("last_latch_s", max),
        "max_latch_time_spread_s": val("latch_time_spread_s", max),
        "worst_score": float(max(r["score"] for r in rings)),
        "mean_motor_energy_j": float(np.mean([r["motor_energy_j"] for r in rings])),
        "peak_tension_n": float(max(r["peak_tension_n"] for r in rings)),
        "friction_nms_mean_per_ring": [float(x) for x in drawn.friction_nms.mean(axis=(1, 2))],
        "capstan_mu_per_ring": None if drawn.capstan_mu is None else [float(x) for x in drawn.capstan_mu],
        "per_section": per_section,
        "per_ring": rings,
    }


def csv_rows(res: SearchResult) -> tuple[np.ndarray, np.ndarray]:
    """(times (steps + 1,), tension (steps + 1, profiles)): every step's tension from its start;
    the last row, at the episode's end, ends the schedule (repeats the last step's value)."""
    space = res.space
    tension = space.tension_n(res.best_x)[:, : space.profiles]
    times = np.append(space.step_starts_s(), space.steps * space.control_dt_s)
    tension = np.vstack([tension, tension[-1:]])
    return times, (tension[:, 0] if space.profiles == 1 else tension)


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


def bisect_deadline(attempt, lo: float, hi: float, tol_s: float):
    """The shortest t_d in [lo, hi] (to tol_s) at which `attempt(t_d, warm) -> (result, ok)`
    succeeds, assuming a longer t_d is never harder; None if hi fails. ok None: interrupted, stop.
    Each attempt after the first starts from the last success's profile (`result.best_x`, its
    knots at the same fractions of the episode). Returns (t_d or None, the last result)."""
    r, ok = attempt(hi, None)
    if not ok:
        return None, r
    best, warm = hi, r.best_x
    while hi - lo > tol_s:
        mid = 0.5 * (lo + hi)
        r, ok = attempt(mid, warm)
        if ok is None:
            break
        if ok:
            hi, best, warm = mid, mid, r.best_x
        else:
            lo = mid
    return best, r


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


def _check(args, geometry, params) -> None:
    def need(ok, msg):
        if not ok:
            raise UsageError(msg)

    fin = lambda v: v is not None and math.isfinite(v)  # noqa: E731
    need(params.sections <= MAX_SECTIONS, f"--sections must lie in [3, {MAX_SECTIONS}], got {params.sections}")
    need(2 <= args.knots <= MAX_KNOTS, f"--knots must lie in [2, {MAX_KNOTS}], got {args.knots}")
    need(args.generations >= 1, f"--generations must be >= 1, got {args.generations}")
    need(args.popsize is None or args.popsize >= 2, f"--popsize must be >= 2, got {args.popsize}")
    need(args.ensemble >= 1, f"--ensemble must be >= 1, got {args.ensemble}")
    need(args.eval_rings >= 0, f"--eval-rings must be >= 0, got {args.eval_rings}")
    need(args.print_every >= 0, f"--print-every must be >= 0, got {args.print_every}")
    need(fin(args.sigma0) and 0 < args.sigma0 <= 1, f"--sigma0 must lie in (0, 1], got {args.sigma0!r}")
    for name in ("friction_spread", "hinge_scatter", "mu_spread"):
        v = getattr(args, name)
        need(fin(v) and 0 <= v < 1, f"--{name.replace('_', '-')} must lie in [0, 1), got {v!r}")
    need(
        args.friction_nms is None or (fin(args.friction_nms) and args.friction_nms >= 0),
        f"--friction-nms must be finite and >= 0, got {args.friction_nms!r}",
    )
    if args.friction_nms is not None or params.hinge_damper_nms > 0:
        from kernels.ring import check_braking

        # the stiffest hinge a draw can give
        nominal = params.friction_nms if args.friction_nms is None else args.friction_nms
        highest = nominal * (1 + args.friction_spread) * (1 + args.hinge_scatter)
        check_braking(params, geometry, highest, "--friction-nms times (1 + --friction-spread) (1 + --hinge-scatter)")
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
    from kernels.geometry import load_section
    from kernels.ring import RING_FILE, load_ring

    if args.ring_file is not None and not Path(args.ring_file).is_file():
        raise UsageError(f"--ring-file not found: {args.ring_file}")
    geometry = load_section()
    params = load_ring(args.ring_file or RING_FILE)
    if args.sections is not None:
        if not 3 <= args.sections:
            raise UsageError(f"--sections must be >= 3, got {args.sections}")
        params = dataclasses.replace(params, sections=args.sections)
    if args.shortest_deadline is not None:
        lohi = parse_float_list(args.shortest_deadline, "--shortest-deadline")
        if len(lohi) != 2 or not lohi[0] < lohi[1]:
            raise UsageError(f"--shortest-deadline must be LO,HI with LO < HI, got {args.shortest_deadline!r}")
        args.deadlines = lohi
    else:
        args.deadlines = [geometry.deploy_time_s if args.deadline_s is None else args.deadline_s]
    _check(args, geometry, params)
    import warp as wp

    wp.config.quiet = True
    try:
        wp.get_device(args.device)
    except (RuntimeError, ValueError) as err:
        raise UsageError(f"--device {args.device!r} is not available ({err})") from None
    if not wp.get_device(args.device).is_cpu and not args.device.startswith("cuda"):
        raise UsageError(f"--device must be cpu or cuda[:N], got {args.device!r}")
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
        if res.stop == "interrupted":
            raise KeyboardInterrupt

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
        chosen.stop = "interrupted"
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
