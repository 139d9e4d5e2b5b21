"""The best open-loop motor-tension profiles of a ring design: CMA-ES over ensembles of rings
(truss-search, train/commands/truss_search.py, says what a profile, a score and success are).

A profile is piecewise linear in time through knot values per motor (ProfileSpace); each
population member is scored on a fixed ensemble of rings (ring_draws, RingBatch: the whole
population's rings in one batched kernel launch per control step); run_search runs CMA-ES (the
`cma` package) and keeps the best; bisect_deadline finds the shortest deadline a design keeps.

Warp and the kernels are imported where used.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from envs.score import UNLATCHED_SCORE, latched_scores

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
    interruption: BaseException | None = None  # what stopped it (stop "interrupted"): SIGINT's or SIGTERM's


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
    """CMA-ES over the knot values; returns the best profile seen. KeyboardInterrupt (and its
    kinds: a SIGTERM's) is caught: the result is then the best so far, with stop = "interrupted"
    and the exception in `interruption`."""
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
    except KeyboardInterrupt as stop:  # SIGINT, or SIGTERM as the command raises it (train.cli.run_main)
        res.stop, res.interruption = "interrupted", stop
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
