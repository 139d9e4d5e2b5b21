"""A ring controller trained on the ring: its configuration file (assets/ring-control/*.toml).

The file names the actuation design the controller is trained for, the rings it must deploy
(drawn per ring: `RingRandomization`), the reward on the ring's figures (`RingReward`), the
policy network and the evaluation ensemble on which the best policy is chosen. The env is
`envs.ring_env.RingDeployEnv` with these options; the training hooks are train.structures.ring.RingControlTraining.

The policy (`policy` table) is a plain rsl-rl MLP on the whole ring's observation (every
section's [phi_k, phidot_k] and t, normalized by rsl-rl's empirical normalization) with one
Gaussian output a_m per motor: the log of the motor tension over a nominal one,
T_m = min(T_nom exp(a_m), T_max). The tensions a deployment in about 10 s needs are a few
percent of T_max: a policy whose output starts near zero then starts from a ring that deploys,
explores in proportion to the tension, and never reaches a zero tension where a clip would
leave it no gradient (with T = T_nom (1 + a), PPO drove one motor's tension into the clip at
zero and the ring stopped deploying for good: docs/results/ring-2026-12.md).

A top-level `base = "other.toml"` starts the file from another ring-control file's tables (its
path relative to this file's folder), which this file's keys then replace one by one: a design
varied from another (more sections, another damper) keeps one copy of what it shares.

A `[ppo]` table replaces keys of assets/train.toml's for this controller (its horizon is the
whole 300-step episode: the charges for a section left unlatched come at its end).
A `[governor]` table sets the model-based controller's settings for this design
(envs.controllers.governor.GovernorSettings; its defaults where absent): what `truss-eval --governor`
runs and what a residual adds to (`policy.governor_residual_n`, in newtons) or scales
(`policy.governor_residual_fraction`: T = T_gov (1 + f clip(a, -1, 1)), a reach in proportion to the
governor's own tension).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from envs.cases import TRAIN_SCHEMA
from envs.controllers.governor import GovernorSettings
from envs.limits import check_ring_draws
from envs.ring_mismatch import RING_MISMATCH_SCHEMA, RingMismatch, ring_mismatch_from_table
from kernels.bounds import MAX_CAPSTAN_MU, MAX_SUBSTEPS, MAX_TENSION_N
from kernels.configfile import ASSETS_DIR, ConfigError, Field, read_toml_with_base, validate
from kernels.ring import friction_scatter_nms

RING_CONTROL_DIR = ASSETS_DIR / "ring-control"
# The action's tensions [N]: a whole-ring controller's nominal tension, a residual's reach over the
# governor's (the same bounds for a ring-control file's [policy] and a policy.json's keys): a few
# percent of T_max deploy a ring in 10 s, and a tension of 1e308 made the tables NaN
NOMINAL_TENSION_N = (1e-3, 100.0)
GOVERNOR_RESIDUAL_N_MAX = 100.0
# a residual over the governor: an action per motor, or one added to every motor's tension
RESIDUAL_OUTPUTS = ("per-motor", "shared")

_OPT = dict(required=False)
SCHEMA = {
    "design": {  # RingParams fields over assets/ring.toml (kernels.ring checks them)
        "sections": Field(int, low=3, **_OPT, default=None),
        "motors": Field(int, low=1, **_OPT, default=None),
        "grading": Field(str, **_OPT, default=None),
        "capstan_mu": Field(float, low=0.0, high=MAX_CAPSTAN_MU, **_OPT, default=None),
        "design_capstan_mu": Field(float, low=0.0, high=MAX_CAPSTAN_MU, **_OPT, default=None),
        "pulley_radii_m": Field(list, **_OPT, default=None),
        "tension_max_n": Field(float, low=0.0, low_open=True, high=MAX_TENSION_N, **_OPT, default=None),
        "hinge_damper_nms": Field(float, low=0.0, high=0.1, **_OPT, default=None),
        "tension_slew_n_per_s": Field(float, low=0.0, low_open=True, **_OPT, default=None),
        # RK4 substeps per control period: a heavier damper needs more (kernels/bounds.py)
        "substeps": Field(int, low=1, high=MAX_SUBSTEPS, **_OPT, default=None),
    },
    "rings": {
        "friction_nms": Field(list),
        "hinge_scatter": Field(float, low=0.0, high=0.9, **_OPT, default=0.0),
        "capstan_mu_scale": Field(list, **_OPT, default=[1.0, 1.0]),
    },
    "reward": {
        "case": Field(int, choices=(3,), **_OPT, default=3),
        "latch_velocity_weight": Field(float, low=0.0, high=1e6, **_OPT, default=None),
        # the case's cost-3 terms, per section: the constant ("none": no +1 or indicator), the
        # tracking weights [phi, phidot] of the parabolic reference (before and after t_switch_s
        # alike) and the control weight on (T / T_max)^2 at the section
        "constant": Field(str, choices=("one", "indicator", "none"), **_OPT, default=None),
        "tracking_weights": Field(list, **_OPT, default=None),
        "control_weight": Field(float, low=0.0, high=1e6, **_OPT, default=None),
        "latch_time_weight": Field(float, low=0.0, high=1e6, **_OPT, default=0.0),
        "spread_weight": Field(float, low=0.0, high=1e6, **_OPT, default=0.0),
        "unlatched_velocity_rad_s": Field(float, low=0.0, high=100.0, **_OPT, default=10.0),
        "latch_velocity_cap_rad_s": Field(float, low=0.0, high=100.0, low_open=True, **_OPT, default=5.0),
        # the latch-time charge saturates at this lateness (none by default)
        "latch_time_cap_s": Field(float, low=0.0, high=100.0, low_open=True, **_OPT, default=None),
    },
    "policy": {
        "hidden_dims": Field(list, **_OPT, default=[128.0, 128.0]),
        "activation": Field(str, choices=("tanh", "elu", "relu"), **_OPT, default="elu"),
        "nominal_tension_n": Field(float, low=NOMINAL_TENSION_N[0], high=NOMINAL_TENSION_N[1], **_OPT, default=0.25),
        "init_std": Field(float, low=1e-4, high=10.0, **_OPT, default=0.1),
        # a residual over the model-based controller (envs.controllers.governor): T = T_gov + this * a [N]
        "governor_residual_n": Field(float, low=1e-4, high=GOVERNOR_RESIDUAL_N_MAX, **_OPT, default=None),
        # or a residual that scales the governor's tension: T = T_gov (1 + this * clip(a, -1, 1))
        "governor_residual_fraction": Field(float, low=1e-4, high=1.0, **_OPT, default=None),
        # that residual per motor, or one added to every motor's tension (envs.ring_env)
        "residual_outputs": Field(str, choices=RESIDUAL_OUTPUTS, **_OPT, default="per-motor"),
    },
    "ppo": {
        k: Field(f.kind, f.low, f.high, f.low_open, f.choices, required=False) for k, f in TRAIN_SCHEMA["ppo"].items()
    },
    "governor": {  # every GovernorSettings field, of its type (GovernorSettings checks the values)
        f.name: Field({"float": float, "bool": bool}[f.type], **_OPT) for f in fields(GovernorSettings)
    },
    # what differs from the model in a real ring, and its faults, drawn per ring at every reset
    # (envs/ring_mismatch.py; none by default)
    "mismatch": RING_MISMATCH_SCHEMA,
    "evaluation": {
        "rings_per_friction": Field(int, low=1, high=4096, **_OPT, default=16),
        "friction_nms": Field(list, **_OPT, default=None),
        "seed": Field(int, low=0, **_OPT, default=1234),
    },
}


@dataclass(frozen=True)
class RingRandomization:
    """What differs from ring to ring, drawn per ring (training: at its reset)."""

    friction_nms: tuple[float, float] = (0.001, 0.001)  # per ring, uniform in [low, high]
    hinge_scatter: float = 0.0  # per hinge, that friction times a factor uniform in 1 +- s
    capstan_mu_scale: tuple[float, float] = (1.0, 1.0)  # the real cable's mu_p over the design's

    def __post_init__(self):
        check_ring_draws(self.friction_nms, self.hinge_scatter, self.capstan_mu_scale)

    @property
    def highest_friction_nms(self) -> float:
        """The largest hinge friction a draw can give (what the integrator's bound must admit)."""
        return self.friction_nms[1] * (1.0 + self.hinge_scatter)

    @property
    def varies(self) -> bool:
        return (
            self.friction_nms[0] != self.friction_nms[1]
            or self.hinge_scatter > 0
            or self.capstan_mu_scale[0] != self.capstan_mu_scale[1]
        )

    def draw_friction(
        self, generator: torch.Generator, rings: int, sections: int, device, friction_nms: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(rings, sections, 3) hinge frictions [N m s]: a friction per ring (or the given (rings,)),
        each hinge's times its own factor."""
        u = lambda *shape: torch.rand(*shape, generator=generator, device=device, dtype=torch.float64)  # noqa: E731
        lo, hi = self.friction_nms
        per_ring = (
            lo + (hi - lo) * u(rings)
            if friction_nms is None
            else torch.as_tensor(friction_nms, dtype=torch.float64, device=device)
        )
        factor = 1.0 + self.hinge_scatter * (2.0 * u(rings, sections, 3) - 1.0)
        return per_ring.reshape(-1, 1, 1) * factor

    def draw_capstan_scale(self, generator: torch.Generator, rings: int, device) -> torch.Tensor:
        """(rings,) the real cable's mu_p over the design's."""
        lo, hi = self.capstan_mu_scale
        return lo + (hi - lo) * torch.rand(rings, generator=generator, device=device, dtype=torch.float64)


def saturated(x: torch.Tensor, cap: float) -> torch.Tensor:
    """x_c sqrt(1 - exp(-(x / x_c)^2)) for x >= 0: x for x << x_c, growing smoothly to x_c (a
    gradient everywhere, a bounded charge); x itself where the cap is infinite."""
    if not math.isfinite(cap):
        return x
    return cap * torch.sqrt(-torch.expm1(-((x / cap) ** 2)))


@dataclass(frozen=True)
class RingReward:
    """The ring's figures in the reward, added to the case's per-section cost [per s^2]:
    at each section's latch -latch_time_weight (t_latch - t_d)^2 / N, and when a ring's last
    section latches -spread_weight (max - min of its latch times)^2; a section still unlatched
    when a full episode ends counts as latched at the episode's end. The per-section latch charge
    is the case's -w v^2 (envs.episodes), v saturating at latch_velocity_cap_rad_s."""

    latch_time_weight: float = 0.0
    spread_weight: float = 0.0
    # the latch-velocity charge saturates at this speed: the ring's last sections can whip
    # straight at 10 to 40 rad/s, and a charge growing without bound there makes leaving them
    # unlatched (charged at unlatched_velocity_rad_s) the better deal
    latch_velocity_cap_rad_s: float = math.inf
    # the latch-time charge saturates at this lateness |t_latch - t_d|: where the friction is too
    # low for a gentle latch on time, a late gentle latch then pays less than a hard one on time
    latch_time_cap_s: float = math.inf

    def charged_velocity(self, v: torch.Tensor) -> torch.Tensor:
        """The speed the latch charge -w v^2 sees (`saturated` at latch_velocity_cap_rad_s)."""
        return saturated(v, self.latch_velocity_cap_rad_s)

    def charged_lateness_sq(self, dt_s: torch.Tensor) -> torch.Tensor:
        """What the latch-time charge -w dt^2 sees of dt = t_latch - t_d, squared (`saturated`
        at latch_time_cap_s; with no cap |dt|^2, which is dt^2 to the bit)."""
        return saturated(dt_s.abs(), self.latch_time_cap_s) ** 2

    @property
    def active(self) -> bool:
        return bool(self.latch_time_weight or self.spread_weight)


@dataclass
class RingControlConfig:
    path: Path
    raw: dict
    randomization: RingRandomization
    reward: RingReward
    case_reward: dict  # the case's [reward] keys the file replaces
    unlatched_velocity_rad_s: float
    hidden_dims: list[int]
    activation: str
    nominal_tension_n: float | None  # None for a residual over the governor
    init_std: float
    eval_rings_per_friction: int
    eval_friction_nms: list[float]
    eval_seed: int
    design: dict = field(default_factory=dict)  # RingParams fields the file sets (sections, motors, ...)
    ppo: dict = field(default_factory=dict)  # PPO settings the file sets over assets/train.toml
    governor_residual_n: float | None = None  # the action a residual over the governor's tension [N]
    residual_outputs: str = "per-motor"  # that residual per motor, or one for every motor ("shared")
    governor: GovernorSettings = GovernorSettings()  # the model-based controller's settings for this design
    governor_residual_fraction: float | None = None  # or a residual scaling the governor's tension
    mismatch: RingMismatch = RingMismatch()  # the real-world draws of every training ring

    @property
    def case(self) -> int:
        """The case whose cost the file's [reward] adjusts (its `case`, default 3)."""
        return int(self.raw["reward"]["case"])

    @property
    def is_residual(self) -> bool:
        """Whether the policy's action is a residual over the governor (either form)."""
        return self.governor_residual_n is not None or self.governor_residual_fraction is not None

    def env_kwargs(self) -> dict:
        """The keywords of envs.ring_env.RingDeployEnv that this file sets: its rings, reward
        terms and the policy's action (a tension, or a residual over the governor)."""
        return {
            "randomization": self.randomization,
            "ring_reward": self.reward,
            "nominal_tension_n": self.nominal_tension_n,
            "unlatched_velocity_rad_s": self.unlatched_velocity_rad_s,
            "governor_residual_n": self.governor_residual_n,
            "governor_residual_fraction": self.governor_residual_fraction,
            "residual_outputs": self.residual_outputs,
            "governor_settings": self.governor,
            "mismatch": self.mismatch,
        }


def check_nominal_tension(nominal_tension_n) -> None:
    """ValueError unless the nominal tension [N] (None: none) lies in NOMINAL_TENSION_N."""
    lo, hi = NOMINAL_TENSION_N
    n = nominal_tension_n
    if n is not None and not (isinstance(n, (int, float)) and not isinstance(n, bool) and lo <= n <= hi):
        raise ValueError(f"nominal_tension_n must lie in [{lo:g}, {hi:g}] N, got {n!r}")


def check_governor_residual(residual_n, fraction, outputs: str) -> bool:
    """Whether the action is a residual over the governor: added (`residual_n` [N]) or scaling
    its tension (`fraction`), per motor or shared (`outputs`). ValueError names a bad value (the
    ring env's arguments and a policy.json's keys alike)."""

    def number(x):
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    if residual_n is not None and not (number(residual_n) and 0 < residual_n <= GOVERNOR_RESIDUAL_N_MAX):
        raise ValueError(f"governor_residual_n must lie in (0, {GOVERNOR_RESIDUAL_N_MAX:g}] N, got {residual_n!r}")
    if fraction is not None and not (number(fraction) and 0 < fraction <= 1):
        raise ValueError(f"governor_residual_fraction must lie in (0, 1], got {fraction!r}")
    if residual_n is not None and fraction is not None:
        raise ValueError("give governor_residual_n or governor_residual_fraction, not both: a residual has one form")
    if outputs not in RESIDUAL_OUTPUTS:
        raise ValueError(f"residual_outputs must be one of {', '.join(RESIDUAL_OUTPUTS)}, got {outputs!r}")
    residual = residual_n is not None or fraction is not None
    if outputs == "shared" and not residual:
        raise ValueError(
            "residual_outputs='shared' is a residual over the governor: give governor_residual_n or "
            "governor_residual_fraction"
        )
    return residual


def _range(values, where: str) -> tuple[float, float]:
    if len(values) != 2 or values[0] > values[1]:
        raise ConfigError(f"{where} must be [low, high] with low <= high, got {values}")
    return float(values[0]), float(values[1])


def load_ring_control(path: str | Path) -> RingControlConfig:
    """Read and check a ring-control file (every key, before any work)."""
    return ring_control_from_table(read_toml_with_base(Path(path)), str(path), path)


def ring_control_from_record(raw, source: str, path) -> RingControlConfig:
    """The ring-control file a run recorded (run.json "ring_control": the file's tables as
    validated, defaults filled in), checked again as a file's: what --resume continues with,
    whatever the file at `path` holds now. ConfigError naming `source` where it is damaged."""
    if not isinstance(raw, dict) or not all(isinstance(t, dict) for t in raw.values()):
        raise ConfigError(f"{source}: must be the ring-control file's tables, got {raw!r}"[:300])
    # the defaults validate filled in as None are the keys the file left out
    tables = {name: {k: v for k, v in table.items() if v is not None} for name, table in raw.items()}
    return ring_control_from_table(tables, source, path)


def ring_control_from_table(data: dict, source: str, path) -> RingControlConfig:
    """A ring-control file's tables (`source` names them in every error), checked."""
    path = Path(path)
    v = validate(data, SCHEMA, source)
    rings, rew, pol, ev = v["rings"], v["reward"], v["policy"], v["evaluation"]
    try:
        randomization = RingRandomization(
            _range(rings["friction_nms"], f"{source}: rings.friction_nms"),
            rings["hinge_scatter"],
            _range(rings["capstan_mu_scale"], f"{source}: rings.capstan_mu_scale"),
        )
    except ConfigError as err:
        raise ConfigError(str(err) if str(err).startswith(source) else f"{source}: {err}") from None
    dims = pol["hidden_dims"]
    if not dims or any(d != int(d) or not 1 <= d <= 4096 for d in dims):
        raise ConfigError(f"{source}: policy.hidden_dims must be integers in [1, 4096], got {dims}")
    eval_f = ev["friction_nms"] or sorted(
        {randomization.friction_nms[0], sum(randomization.friction_nms) / 2, randomization.friction_nms[1]}
    )
    if any(not 0.0 <= c <= 0.1 for c in eval_f):
        raise ConfigError(f"{source}: evaluation.friction_nms must lie in [0, 0.1] N m s, got {eval_f}")
    design = {k: val for k, val in v["design"].items() if val is not None}
    if "pulley_radii_m" in design:
        design["pulley_radii_m"] = tuple(design["pulley_radii_m"])
    case_reward = {}
    if rew["latch_velocity_weight"] is not None:
        case_reward["latch_velocity_weight"] = rew["latch_velocity_weight"]
    if rew["constant"] is not None:
        case_reward["constant"] = rew["constant"]
    if rew["tracking_weights"] is not None:
        q = rew["tracking_weights"]
        if len(q) != 2 or min(q) < 0 or max(q) > 1e6:
            raise ConfigError(f"{source}: reward.tracking_weights must be [q_phi, q_phidot] in [0, 1e6], got {q}")
        case_reward["q1"] = case_reward["q2"] = q
    if rew["control_weight"] is not None:
        case_reward["r1"] = case_reward["r2"] = rew["control_weight"]
    if rew["latch_velocity_cap_rad_s"] >= rew["unlatched_velocity_rad_s"]:
        raise ConfigError(
            f"{source}: reward.latch_velocity_cap_rad_s ({rew['latch_velocity_cap_rad_s']:g}) must be "
            f"below unlatched_velocity_rad_s ({rew['unlatched_velocity_rad_s']:g}): a section left "
            f"unlatched must cost more than any latch"
        )
    residual = pol["governor_residual_n"] is not None or pol["governor_residual_fraction"] is not None
    if pol["governor_residual_n"] is not None and pol["governor_residual_fraction"] is not None:
        raise ConfigError(
            f"{source}: policy.governor_residual_n and policy.governor_residual_fraction are two forms of "
            f"the residual over the governor: set one"
        )
    if pol["residual_outputs"] != "per-motor" and not residual:
        raise ConfigError(
            f"{source}: policy.residual_outputs = {pol['residual_outputs']!r} is a residual over the "
            f"governor: set policy.governor_residual_n or policy.governor_residual_fraction too"
        )
    try:
        governor = GovernorSettings(**{k: val for k, val in v["governor"].items() if val is not None})
    except ValueError as err:
        raise ConfigError(f"{source}: governor: {err}") from None
    check_design_of(source, design, randomization, [float(c) for c in eval_f])
    ring_reward = RingReward(
        rew["latch_time_weight"],
        rew["spread_weight"],
        rew["latch_velocity_cap_rad_s"],
        math.inf if rew["latch_time_cap_s"] is None else rew["latch_time_cap_s"],
    )
    return RingControlConfig(
        path,
        v,
        randomization,
        ring_reward,
        case_reward,
        rew["unlatched_velocity_rad_s"],
        [int(d) for d in dims],
        pol["activation"],
        None if residual else pol["nominal_tension_n"],  # a residual has no nominal tension
        pol["init_std"],
        ev["rings_per_friction"],
        [float(c) for c in eval_f],
        ev["seed"],
        design,
        {k: val for k, val in v["ppo"].items() if val is not None},
        pol["governor_residual_n"],
        pol["residual_outputs"],
        governor,
        pol["governor_residual_fraction"],
        ring_mismatch_from_table(data.get("mismatch"), source),
    )


def check_design_of(path, design: dict, randomization: RingRandomization, eval_frictions: list[float]) -> None:
    """The file's [design] over assets/ring.toml, its rings and its evaluation ensemble, against
    the integrator's bounds (kernels.bounds), naming the file and the keys: the design itself
    (kernels.ring.check_design), every hinge's friction a draw can give (friction times 1 +
    hinge_scatter, with the design's damper) and every cable's mu_p (the design's times
    capstan_mu_scale). What every command that reads the file (truss-train, truss-eval
    --governor, truss-bench) runs on, checked here once."""
    from kernels.bounds import check_capstan_mu
    from kernels.geometry import load_section
    from kernels.ring import check_braking, check_design, load_ring

    geometry = load_section()
    try:
        params = dataclasses.replace(load_ring(), **design)
        check_design(params, geometry, f"{path}: [design] over assets/ring.toml")
    except (ConfigError, ValueError) as err:
        raise ConfigError(f"{path}: design: {err}" if str(path) not in str(err) else str(err)) from None
    scatter = 1.0 + randomization.hinge_scatter
    try:
        check_braking(
            params, geometry, randomization.highest_friction_nms, f"{path}: rings.friction_nms times 1 + hinge_scatter"
        )
        check_braking(
            params,
            geometry,
            max(eval_frictions) * scatter,
            f"{path}: evaluation.friction_nms times 1 + rings.hinge_scatter",
        )
        mu = design_capstan_mu(params) * randomization.capstan_mu_scale[1]
        check_capstan_mu(mu, f"{path}: the real cable's mu_p, the design's times rings.capstan_mu_scale's high end")
    except ValueError as err:
        raise ConfigError(str(err)) from None


def design_capstan_mu(params) -> float:
    """The mu_p the design was made for (what RingRandomization.capstan_mu_scale multiplies)."""
    return params.capstan_mu if params.design_capstan_mu is None else params.design_capstan_mu


@dataclass
class RingEnsemble:
    """Fixed rings to judge a controller on (the same every evaluation)."""

    friction_nms: list[float]  # each ring's nominal friction
    hinge_friction_nms: np.ndarray  # (R, N, 3)
    capstan_mu: np.ndarray  # (R,) each ring's real mu_p


def ensemble_rings(
    randomization: RingRandomization, frictions_nms, rings_per_friction: int, params, seed: int
) -> RingEnsemble:
    """rings_per_friction rings at each friction, each hinge's friction scattered by the
    randomization's factor (kernels.ring.friction_scatter_nms) and each cable's mu_p drawn from
    its range about the design's, all from one seed."""
    nominal = [float(c) for c in frictions_nms for _ in range(rings_per_friction)]
    rng = np.random.default_rng(seed)
    hinge = friction_scatter_nms(nominal, params.sections, randomization.hinge_scatter, rng)
    mu = design_capstan_mu(params) * rng.uniform(*randomization.capstan_mu_scale, len(nominal))
    return RingEnsemble(nominal, hinge, mu)
