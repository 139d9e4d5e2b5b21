"""What differs between the model and a real truss: randomized per env, in training and evaluation.

A case file's optional `[mismatch]` table (every key off by default, so a case without one trains
and evaluates exactly as before) sets the ranges that each env draws from at every reset:

| key | draw per env and episode |
|---|---|
| `rod_mass_frac` f | each of the 8 rods' mass x U(1 - f, 1 + f), independently |
| `phi0_deg` [lo, hi] | the initial fold angle, U(lo, hi) deg |
| `friction_nms` [lo, hi] | the hinge friction c, U(lo, hi) N m s (`--friction-curriculum` replaces it) |
| `hinge_friction_frac` f | each of the three V hinges' friction c x U(1 - f, 1 + f), independently |
| `phi_noise_rad` s | the measured phi = phi + N(0, s^2), fresh at every control step |
| `phidot_noise_rad_s` s | the measured phidot = phidot + N(0, s^2), fresh at every control step |
| `noise_probability` p | with probability p an episode's sensors have that noise (default 1: every episode) |
| `delay_probability` p | with probability p the torque lags the command by one control period |
| `torque_limit_frac` f | u = u_max (1 + U(-f, f)) clip(a, 0, 1): the delivered torque's scale |

One structure, not a range (a real truss to fine-tune on, docs/robustness.md "Fine-tuning on one real structure"): a
range [x, x] pins `phi0_deg` and `friction_nms`, `delay_probability` and `noise_probability`
0 or 1 pin the delay and the noise, and three keys pin what the fractions above draw (each
refused beside its fraction):

| key | every env and episode |
|---|---|
| `rod_mass_factors` [f1 .. f8] | the rods' masses x f, in `kernels.section.ROD_NAMES` order |
| `hinge_friction_factors` [top, diagonal, bottom] | the V hinges' friction c x each factor |
| `torque_limit_factor` f | u = u_max f clip(a, 0, 1) |

Only the policy's observation is noisy; the critic sees the true state. `EVAL_AXES` are the
evaluation's axes (`truss-eval --mismatch AXIS`), each a `Mismatch` on its own; "all" is every
axis at once. Nothing here imports the env: `envs.section_env` applies what this module draws.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from kernels.configfile import ConfigError, Field, check_value
from kernels.section import ROD_NAMES

MISMATCH_SCHEMA = {
    "rod_mass_frac": Field(float, low=0.0, high=0.5, required=False, default=0.0),
    "phi0_deg": Field(list, required=False, default=None),
    "friction_nms": Field(list, required=False, default=None),
    "hinge_friction_frac": Field(float, low=0.0, high=0.9, required=False, default=0.0),
    "phi_noise_rad": Field(float, low=0.0, required=False, default=0.0),
    "phidot_noise_rad_s": Field(float, low=0.0, required=False, default=0.0),
    "noise_probability": Field(float, low=0.0, high=1.0, required=False, default=1.0),
    "delay_probability": Field(float, low=0.0, high=1.0, required=False, default=0.0),
    "torque_limit_frac": Field(float, low=0.0, high=0.5, required=False, default=0.0),
    "rod_mass_factors": Field(list, required=False, default=None),
    "hinge_friction_factors": Field(list, required=False, default=None),
    "torque_limit_factor": Field(float, low=0.5, high=1.5, required=False, default=None),
}
# the pinned keys, each beside the fraction it replaces, and its length and bounds
PINNED = {
    "rod_mass_factors": ("rod_mass_frac", len(ROD_NAMES), 0.5, 1.5),
    "hinge_friction_factors": ("hinge_friction_frac", 3, 0.1, 1.9),
}

# A 12-bit absolute encoder's quantization noise, q / sqrt(12) with q = 2 pi / 4096, and that of
# its rate differenced over one 0.05 s control period, sqrt(2) sigma / dt (docs/robustness.md).
ENCODER12_PHI_NOISE_RAD = 2.0 * math.pi / 4096 / math.sqrt(12.0)
ENCODER12_PHIDOT_NOISE_RAD_S = math.sqrt(2.0) * ENCODER12_PHI_NOISE_RAD / 0.05


@dataclass(frozen=True)
class Mismatch:
    """The ranges of one `[mismatch]` table (see the module docstring); the default is none."""

    rod_mass_frac: float = 0.0
    phi0_deg: tuple[float, float] | None = None
    friction_nms: tuple[float, float] | None = None
    hinge_friction_frac: float = 0.0
    phi_noise_rad: float = 0.0
    phidot_noise_rad_s: float = 0.0
    noise_probability: float = 1.0  # the share of episodes whose sensors are noisy
    delay_probability: float = 0.0
    torque_limit_frac: float = 0.0
    rod_mass_factors: tuple[float, ...] | None = None  # pinned (ROD_NAMES order)
    hinge_friction_factors: tuple[float, float, float] | None = None  # pinned (top, diagonal, bottom)
    torque_limit_factor: float | None = None  # pinned

    @property
    def enabled(self) -> bool:
        return self != Mismatch()

    @property
    def per_rod(self) -> bool:
        """Per-env rod masses (drawn or pinned)."""
        return bool(self.rod_mass_frac) or self.rod_mass_factors is not None

    @property
    def per_hinge(self) -> bool:
        """Per-env hinge frictions (drawn or pinned)."""
        return bool(self.hinge_friction_frac) or self.hinge_friction_factors is not None

    @property
    def noisy(self) -> bool:
        return self.phi_noise_rad > 0.0 or self.phidot_noise_rad_s > 0.0

    @property
    def hinge_factor_max(self) -> float:
        """The largest factor a V hinge's friction is multiplied by (drawn or pinned; 1 for none)."""
        if self.hinge_friction_factors is not None:
            return float(max(self.hinge_friction_factors))
        return 1.0 + self.hinge_friction_frac

    def highest_friction_nms(self, frictions_nms=()) -> float:
        """The largest hinge friction a draw can give: the friction range's high end (else the
        largest of `frictions_nms`, what the env runs at without a range) times hinge_factor_max."""
        base = self.friction_nms[1] if self.friction_nms is not None else max(frictions_nms, default=0.0)
        return float(base) * self.hinge_factor_max

    def phi0_range_rad(self):
        return None if self.phi0_deg is None else tuple(math.radians(v) for v in self.phi0_deg)

    def combine(self, other: "Mismatch") -> "Mismatch":
        """Every range of both (the other's where both set one)."""
        return dataclasses.replace(
            self,
            **{
                f.name: getattr(other, f.name) for f in dataclasses.fields(other) if getattr(other, f.name) != f.default
            },
        )

    def as_dict(self) -> dict:
        return {
            f.name: (list(v) if isinstance(v, tuple) else v)
            for f in dataclasses.fields(self)
            if (v := getattr(self, f.name)) != f.default
        }


def _range(where: str, value, low: float, high: float, unit: str):
    if value is None:
        return None
    if len(value) != 2 or not (low <= value[0] <= value[1] <= high):
        raise ConfigError(f"{where} must be [low, high] with {low:g} <= low <= high <= {high:g} {unit}, got {value!r}")
    return (float(value[0]), float(value[1]))


def from_table(table: dict | None, source: str = "[mismatch]") -> Mismatch:
    """A `Mismatch` from a validated or raw `[mismatch]` table (unknown keys and bad values refused)."""
    table = table or {}
    values = {}
    for key, value in table.items():
        if key not in MISMATCH_SCHEMA:
            raise ConfigError(f"{source}: unknown key mismatch.{key} (known: {', '.join(MISMATCH_SCHEMA)})")
        values[key] = value if value is None else check_value(f"{source}: mismatch.{key}", value, MISMATCH_SCHEMA[key])
    values["phi0_deg"] = _range(f"{source}: mismatch.phi0_deg", values.get("phi0_deg"), 0.5, 170.0, "deg")
    values["friction_nms"] = _range(f"{source}: mismatch.friction_nms", values.get("friction_nms"), 0.0, 1.0, "N m s")
    for key, (frac, n, low, high) in PINNED.items():
        v = values.get(key)
        if v is None:
            continue
        if len(v) != n or not all(low <= x <= high for x in v):
            raise ConfigError(f"{source}: mismatch.{key} must be {n} factors in [{low:g}, {high:g}], got {v!r}")
        if values.get(frac):
            raise ConfigError(f"{source}: mismatch.{key} pins what mismatch.{frac} draws: give one of them")
        values[key] = tuple(v)
    noisy = values.get("phi_noise_rad") or values.get("phidot_noise_rad_s")
    if values.get("noise_probability", 1.0) < 1.0 and not noisy:
        raise ConfigError(
            f"{source}: mismatch.noise_probability = {values['noise_probability']!r} needs "
            f"mismatch.phi_noise_rad or mismatch.phidot_noise_rad_s"
        )
    if values.get("torque_limit_factor") is not None and values.get("torque_limit_frac"):
        raise ConfigError(
            f"{source}: mismatch.torque_limit_factor pins what mismatch.torque_limit_frac draws: give one of them"
        )
    mismatch = Mismatch(**{k: v for k, v in values.items() if v is not None})
    if mismatch.friction_nms is not None:
        check_friction_draws(mismatch, (), f"{source}: mismatch.friction_nms")
    return mismatch


def check_friction_draws(mismatch: Mismatch, frictions_nms, what: str) -> None:
    """ConfigError where a draw of `mismatch` can give a hinge more friction than the integrator
    holds (kernels.bounds.check_friction with section.toml's substeps): the friction range's high
    end, or each of `frictions_nms` (the frictions it runs at without one), times the largest
    hinge factor. `what` names where the frictions come from (file and key, or flag)."""
    from kernels.bounds import check_friction
    from kernels.geometry import load_section

    factor = mismatch.hinge_factor_max
    if factor != 1.0:
        what += (
            f" times {factor:g} (1 + mismatch.hinge_friction_frac)"
            if mismatch.hinge_friction_factors is None
            else f" times {factor:g} (the largest of mismatch.hinge_friction_factors)"
        )
    try:
        check_friction(mismatch.highest_friction_nms(frictions_nms), load_section(), what)
    except ValueError as err:
        raise ConfigError(str(err)) from None


# The evaluation's axes: the ranges of issue 15 (friction per hinge and sensor noise: choices,
# docs/robustness.md). Delay: every draw lags (a structure has the delay or not; with it is the test).
EVAL_AXES = {
    "mass": Mismatch(rod_mass_frac=0.1),
    "phi0": Mismatch(phi0_deg=(5.0, 15.0)),
    "friction": Mismatch(friction_nms=(0.0003, 0.002)),
    "hinge-friction": Mismatch(hinge_friction_frac=0.5),
    "noise": Mismatch(phi_noise_rad=ENCODER12_PHI_NOISE_RAD, phidot_noise_rad_s=ENCODER12_PHIDOT_NOISE_RAD_S),
    "delay": Mismatch(delay_probability=1.0),
    "torque-limit": Mismatch(torque_limit_frac=0.1),
}


AXIS_NAMES = ("all", "nominal", *EVAL_AXES)

# A case's [selection] table: the best policy of a section run is the one that fails the
# criterion on the fewest of these seeded draws (train/structures/section.py), not the one
# with the best worst deployment at the evaluation's frictions.
SELECTION_SCHEMA = {
    "axis": Field(str, choices=AXIS_NAMES, required=False, default=None),
    "draws": Field(int, low=1, high=100_000, required=False, default=256),
    "seed": Field(int, low=0, high=2**62, required=False, default=1234),  # not truss-eval's 0
}


@dataclass(frozen=True)
class Selection:
    """The draws that choose a run's best policy (a `[selection]` table; none by default)."""

    axis: str | None = None
    draws: int = 256
    seed: int = 1234

    @property
    def enabled(self) -> bool:
        return self.axis is not None


def selection_from_table(table: dict | None, checked: dict, source: str) -> Selection:
    """The `[selection]` table as written (`table`, None if absent) and as validated (`checked`)."""
    if table is None:
        return Selection()
    if checked["axis"] is None:
        raise ConfigError(f"{source}: [selection] needs selection.axis (one of {', '.join(AXIS_NAMES)})")
    return Selection(**checked)


def axis(name: str) -> Mismatch:
    """An evaluation axis by name, "all" of them together, or "nominal" (none)."""
    if name == "nominal":
        return Mismatch()
    if name == "all":
        out = Mismatch()
        for m in EVAL_AXES.values():
            out = out.combine(m)
        return out
    if name not in EVAL_AXES:
        raise ConfigError(f"unknown mismatch axis {name!r} (known: all, nominal, {', '.join(EVAL_AXES)})")
    return EVAL_AXES[name]


def _pinned(values, like: torch.Tensor):
    return None if values is None else torch.tensor(values, dtype=like.dtype, device=like.device)


class Draws:
    """Per-env draws of the mismatches (masses, hinge factors, torque scale, delay, noisy sensors)."""

    def __init__(self, mismatch: Mismatch, num_envs: int, device):
        self.m = mismatch
        ones = lambda *shape: torch.ones(*shape, dtype=torch.float64, device=device)  # noqa: E731
        self.rod_mass_factors = ones(num_envs, len(ROD_NAMES))  # ROD_NAMES order
        self.hinge_factors = ones(num_envs, 3)  # top, diagonal, bottom
        self.torque_scale = torch.ones(num_envs, device=device)
        self.delayed = torch.zeros(num_envs, dtype=torch.bool, device=device)
        self.noisy = torch.ones(num_envs, dtype=torch.bool, device=device)  # this episode's sensors have the noise
        # the pinned factors, made once (a captured step copies nothing from the host)
        self.pinned_rod_masses = _pinned(mismatch.rod_mass_factors, self.rod_mass_factors)
        self.pinned_hinges = _pinned(mismatch.hinge_friction_factors, self.hinge_factors)

    def draw(self, draw, generator: torch.Generator) -> None:
        """New draws for the envs a reset draws for (`draw`, envs.reset_draws), in a fixed order
        (reproducible from the env's seed)."""

        def spread(frac, *shape):
            u = draw.rand(*shape, generator=generator, dtype=torch.float64)
            return 1.0 + frac * (2.0 * u - 1.0)

        if self.m.rod_mass_frac:
            draw.put(self.rod_mass_factors, spread(self.m.rod_mass_frac, len(ROD_NAMES)))
        elif self.m.rod_mass_factors is not None:
            draw.put(self.rod_mass_factors, self.pinned_rod_masses)
        if self.m.hinge_friction_frac:
            draw.put(self.hinge_factors, spread(self.m.hinge_friction_frac, 3))
        elif self.m.hinge_friction_factors is not None:
            draw.put(self.hinge_factors, self.pinned_hinges)
        if self.m.torque_limit_frac:
            draw.put(self.torque_scale, spread(self.m.torque_limit_frac).to(self.torque_scale.dtype))
        elif self.m.torque_limit_factor is not None:
            self.torque_scale.masked_fill_(draw.done, self.m.torque_limit_factor)
        if self.m.delay_probability:
            p = self.m.delay_probability
            if p < 1.0:
                draw.put(self.delayed, draw.rand(generator=generator) < p)
            else:
                self.delayed.masked_fill_(draw.done, True)
        if self.m.noisy and self.m.noise_probability < 1.0:
            p = self.m.noise_probability
            if p > 0.0:
                draw.put(self.noisy, draw.rand(generator=generator) < p)
            else:
                self.noisy.masked_fill_(draw.done, False)

    def state_dict(self) -> dict:
        names = ("rod_mass_factors", "hinge_factors", "torque_scale", "delayed", "noisy")
        return {k: getattr(self, k).clone() for k in names}

    def load_state_dict(self, saved: dict) -> None:
        for k, v in saved.items():
            getattr(self, k).copy_(v)
