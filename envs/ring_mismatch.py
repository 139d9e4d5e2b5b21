"""What differs between the ring model and a real ring, and its faults: drawn per ring at every reset.

The ring's counterpart of envs/mismatch.py. A ring-control file's optional `[mismatch]` table
sets the ranges (none by default: a file without one trains and evaluates as before; the
evaluation's defaults are assets/ring-mismatch.toml):

| key | draw per ring and episode |
|---|---|
| `phi_noise_rad` s | every section's measured phi = phi + N(0, s^2), fresh at every control step |
| `phidot_noise_rad_s` s | every section's measured phidot = phidot + N(0, s^2), fresh at every step |
| `delay_probability` p | with probability p the ring's motors apply the previous period's command |
| `tension_gain_frac` f | each motor pulls its command times U(1 - f, 1 + f) (its calibration) |
| `tension_limit_frac` f | the ring's motors pull at most T_max U(1 - f, 1 + f) |
| `rod_mass_frac` f | the ring's horizontal, diagonal and vertical rods weigh U(1 - f, 1 + f) times theirs |
| `phi0_spread_deg` d | each section starts at phi0 + U(-d, d) deg (the ring then closes: kernels.ring.ring_reset) |
| `damper_frac` f | each hinge's damper (RingParams.hinge_damper_nms) times U(1 - f, 1 + f) |
| `dead_motor` | faults: "any", one motor drawn per ring pulls nothing from the start |
| `stuck_motor` | "any": one motor drawn per ring holds the tension it pulls at a moment drawn |
|  | uniformly in [stuck_after_s, t_d] from then on |

A fault key may also name a motor (0 .. M - 1), or "each" (evaluation: ring j's motor is j mod M,
so that K rings cover every motor alike). The controller sees the measured state (the policy's
observation and the governor's input); the critic and the reward see the true one. The
governor is told the commands, not what a miscalibrated or faulty motor pulled. Nothing here
imports the env: envs.ring_env applies what `RingDraws` draws.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from envs.mismatch import ENCODER12_PHI_NOISE_RAD, ENCODER12_PHIDOT_NOISE_RAD_S
from kernels.configfile import ASSETS_DIR, ConfigError, Field, read_toml, validate

RING_MISMATCH_FILE = ASSETS_DIR / "ring-mismatch.toml"
FAULT_CHOICES = ("any", "each")  # or a motor index
STUCK_AFTER_S = 2.0  # a motor sticks at a moment after this [s] (the "after 2 s")

_OPT = dict(required=False)
RING_MISMATCH_SCHEMA = {
    # an encoder of 8 bits or finer: these bounds are a hundred times a 12-bit encoder's noise
    "phi_noise_rad": Field(float, low=0.0, high=0.05, **_OPT, default=0.0),
    "phidot_noise_rad_s": Field(float, low=0.0, high=2.0, **_OPT, default=0.0),
    "delay_probability": Field(float, low=0.0, high=1.0, **_OPT, default=0.0),
    "tension_gain_frac": Field(float, low=0.0, high=0.5, **_OPT, default=0.0),
    "tension_limit_frac": Field(float, low=0.0, high=0.5, **_OPT, default=0.0),
    "rod_mass_frac": Field(float, low=0.0, high=0.5, **_OPT, default=0.0),
    "phi0_spread_deg": Field(float, low=0.0, high=4.0, **_OPT, default=0.0),
    "damper_frac": Field(float, low=0.0, high=0.9, **_OPT, default=0.0),
    "dead_motor": Field(object, **_OPT, default=None),
    "stuck_motor": Field(object, **_OPT, default=None),
    "stuck_after_s": Field(float, low=0.0, high=1000.0, **_OPT, default=STUCK_AFTER_S),
}


@dataclass(frozen=True)
class RingMismatch:
    """The ranges of one ring `[mismatch]` table (module docstring); the default is none."""

    phi_noise_rad: float = 0.0
    phidot_noise_rad_s: float = 0.0
    delay_probability: float = 0.0
    tension_gain_frac: float = 0.0
    tension_limit_frac: float = 0.0
    rod_mass_frac: float = 0.0
    phi0_spread_deg: float = 0.0
    damper_frac: float = 0.0
    dead_motor: str | int | None = None  # FAULT_CHOICES or a motor index
    stuck_motor: str | int | None = None
    stuck_after_s: float = STUCK_AFTER_S

    @property
    def enabled(self) -> bool:
        return self != RingMismatch(stuck_after_s=self.stuck_after_s)

    @property
    def noisy(self) -> bool:
        return self.phi_noise_rad > 0.0 or self.phidot_noise_rad_s > 0.0

    @property
    def faults(self) -> bool:
        return self.dead_motor is not None or self.stuck_motor is not None

    def check_motors(self, motors: int, source: str = "[mismatch]") -> None:
        """A fault naming a motor names one of the ring's."""
        for name in ("dead_motor", "stuck_motor"):
            v = getattr(self, name)
            if isinstance(v, int) and not 0 <= v < motors:
                raise ConfigError(
                    f"{source}: {name} must be {' or '.join(FAULT_CHOICES)} or a motor in 0..{motors - 1}, got {v}"
                )


def _fault(value, name: str, source: str):
    if value is None or value in FAULT_CHOICES:
        return value
    if isinstance(value, int) and not isinstance(value, bool) and value >= 0:
        return value
    raise ConfigError(
        f"{source}: {name} must be {' or '.join(repr(c) for c in FAULT_CHOICES)} or a motor index, got {value!r}"
    )


def ring_mismatch_from_table(table: dict | None, source: str) -> RingMismatch:
    """A RingMismatch from a `[mismatch]` table (every key checked, named with `source`)."""
    if table is None:
        return RingMismatch()
    v = validate({"mismatch": table}, {"mismatch": RING_MISMATCH_SCHEMA}, source)["mismatch"]
    v["dead_motor"] = _fault(v["dead_motor"], "dead_motor", source)
    v["stuck_motor"] = _fault(v["stuck_motor"], "stuck_motor", source)
    return RingMismatch(**v)


def load_ring_mismatch(path=RING_MISMATCH_FILE) -> dict[str, RingMismatch]:
    """The evaluation's axes of a ring mismatch file (assets/ring-mismatch.toml): a RingMismatch
    per table, by the table's name."""
    doc = read_toml(path)
    if not doc:
        raise ConfigError(f"{path}: no axes (a table per axis)")
    out = {}
    for name, table in doc.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: {name} must be a table of a mismatch's ranges, got {table!r}")
        out[name] = ring_mismatch_from_table(table, f"{path} [{name}]")
    return out


def encoder_noise() -> RingMismatch:
    """A 12-bit absolute encoder at every hinge (envs.mismatch: the section's noise axis)."""
    return RingMismatch(phi_noise_rad=ENCODER12_PHI_NOISE_RAD, phidot_noise_rad_s=ENCODER12_PHIDOT_NOISE_RAD_S)


class RingDraws:
    """Per-ring draws of a RingMismatch, kept on the env's device (R rings, M motors, N sections);
    `draw` writes those of the rings a reset draws for (envs.reset_draws)."""

    def __init__(self, mismatch: RingMismatch, rings: int, motors: int, sections: int, device):
        self.m = mismatch
        self.motors, self.sections = motors, sections
        ones = lambda *shape: torch.ones(*shape, dtype=torch.float64, device=device)  # noqa: E731
        self.gain = ones(rings, motors)  # each motor's tension over its command
        self.limit = ones(rings)  # the motors' limit over T_max
        self.delayed = torch.zeros(rings, dtype=torch.bool, device=device)
        self.mass = ones(rings, 3)  # horizontal, diagonal, vertical rods over their design masses
        self.phi0_offset_rad = torch.zeros(rings, sections, dtype=torch.float64, device=device)
        self.damper = ones(rings, sections, 3)  # each hinge's damper over the design's
        self.dead = torch.full((rings,), -1, dtype=torch.long, device=device)  # the dead motor (-1: none)
        self.stuck = torch.full((rings,), -1, dtype=torch.long, device=device)  # the stuck motor (-1: none)
        self.stuck_at_s = torch.full((rings,), math.inf, dtype=torch.float64, device=device)
        self.ring_index = torch.arange(rings, device=device)

    def draw(self, draw, generator: torch.Generator, deploy_time_s: float) -> None:
        m = self.m

        def spread(frac, *shape):
            return 1.0 + frac * (2.0 * draw.rand(*shape, generator=generator, dtype=torch.float64) - 1.0)

        if m.tension_gain_frac:
            draw.put(self.gain, spread(m.tension_gain_frac, self.motors))
        if m.tension_limit_frac:
            draw.put(self.limit, spread(m.tension_limit_frac))
        if m.delay_probability:
            p = m.delay_probability
            if p < 1.0:
                draw.put(self.delayed, draw.rand(generator=generator) < p)
            else:
                self.delayed.masked_fill_(draw.done, True)
        if m.rod_mass_frac:
            draw.put(self.mass, spread(m.rod_mass_frac, 3))
        if m.phi0_spread_deg:
            d = math.radians(m.phi0_spread_deg)
            draw.put(
                self.phi0_offset_rad,
                d * (2.0 * draw.rand(self.sections, generator=generator, dtype=torch.float64) - 1.0),
            )
        if m.damper_frac:
            draw.put(self.damper, spread(m.damper_frac, self.sections, 3))
        if m.dead_motor is not None:
            draw.put(self.dead, self._motor(m.dead_motor, draw, generator))
        if m.stuck_motor is not None:
            draw.put(self.stuck, self._motor(m.stuck_motor, draw, generator))
            u = draw.rand(generator=generator, dtype=torch.float64)
            draw.put(self.stuck_at_s, m.stuck_after_s + (max(deploy_time_s, m.stuck_after_s) - m.stuck_after_s) * u)

    def _motor(self, which, draw, generator: torch.Generator) -> torch.Tensor:
        """The faulty motor of each ring drawn for: a given index, one drawn uniformly, or ring j's j mod M."""
        if isinstance(which, int):
            return torch.full_like(draw.take(self.dead), which)
        if which == "each":
            return draw.take(self.ring_index) % self.motors
        u = draw.rand(generator=generator, dtype=torch.float64)
        return torch.clamp((u * self.motors).long(), max=self.motors - 1)

    STATE = ("gain", "limit", "delayed", "mass", "phi0_offset_rad", "damper", "dead", "stuck", "stuck_at_s")

    def state_dict(self) -> dict:
        return {k: getattr(self, k).clone() for k in self.STATE}

    def load_state_dict(self, saved: dict) -> None:
        for k, v in saved.items():
            getattr(self, k).copy_(v)


def with_axis(base: RingMismatch, **changes) -> RingMismatch:
    return dataclasses.replace(base, **changes)
