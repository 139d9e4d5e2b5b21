"""The ring's design and the kernels' constants (docs/model.md sections 2.6, 2.9, 2.11-2.16).

`RingParams` is what assets/ring.toml adds to the section (`load_ring` reads and checks it); the
module constants are the tolerances and cut-offs the kernels are built with, per scalar type
where rounding sets them.
"""

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from kernels.bounds import MAX_CAPSTAN_MU, MAX_SUBSTEPS, MAX_TENSION_N, check_capstan_mu, check_substeps
from kernels.configfile import RING_FILE, ConfigError, Field, read_toml, validate

SUPPORTS = ("floating", "clamped")
MOTOR_LAYOUTS = ("one", "two")  # the ring file's old names of motors = 1 and 2
GRADINGS = ("uniform", "capstan", "custom")

# RingState.hinge_mode values (docs/model.md sections 2.13, 2.14); the kernels read them by name
MODE_FREE = wp.constant(0)  # turns freely
MODE_LATCHED = wp.constant(1)  # locked straight for good
MODE_STOPPED = wp.constant(2)  # held at the fold stop until the loads would open it

# Gauss-Newton passes of the closure projection: after a smooth substep (drift ~ 1e-10 m, one
# pass is exact to rounding) and after an event (a snapped hinge moves the polygon ~ 1e-3 m).
PROJECTION_PASSES_SMOOTH = 1
PROJECTION_PASSES_EVENT = 4

# Near straight the closure cannot tell where a hinge is: its width moves by a (pi - phi)^2 / 4
# only, under the rounding of sum_k w_k e_k within ~1e-3 rad (float32) or ~1e-7 rad (float64).
# So a hinge within LATCH_ZONE_RAD of straight latches (its record is extrapolated to straight),
# and the 2 x 2 closure solves drop an eigenvalue below CLOSURE_CUT's (relative, absolute) pairs
# for the solve and the projection: times the largest one, or times the matrix's scale far from
# straight (a rounding-size velocity asymmetry of nearly straight sections would otherwise demand
# accelerations ~ w'' phidot dv / w'). The cut-offs only act within the zone.
LATCH_ZONE_RAD = {wp.float32: 3e-3, wp.float64: 5e-6}
CLOSURE_CUT = {wp.float32: (1e-6, 1e-6, 1e-6, 1e-6), wp.float64: (1e-12, 1e-11, 1e-13, 1e-13)}

# A substep is cut into pieces in which no free hinge turns more than PIECE_TURN_RAD, or
# REFINE_STEP_RAD within REFINE_ZONE_RAD of straight, where the diagonal V's hinge offset turns
# over within ~0.06 rad (pieces >= substep / MAX_PIECES). A slow deployment never needs them;
# a fast one whips at the end (the verticals stop moving outward and hand their kinetic energy
# to the hinges: 10 -> 40 rad/s within 20 ms at half tension on 24 sections).
PIECE_TURN_RAD = 0.02
REFINE_ZONE_RAD = 0.2
REFINE_STEP_RAD = 0.003
MAX_PIECES = 128

# At a latch the ring may hold at most this much more kinetic energy than it had at the control
# step's start plus the net work since (the cable's on the hinges less friction and impact
# losses; relative: RK4 keeps a resolved step far within it, a ring started a hair from
# straight ~1e-3, a float32 whip near straight gains 10 to 1e5 times too much). Beyond, the
# latch record's rates are scaled back to it (see energy_scale).
ENERGY_TOL = {wp.float32: 0.1, wp.float64: 0.1}

# Crossings within this fraction of a substep after the first are simultaneous with it (a
# symmetric ring's hinges cross together up to rounding).
EVENT_WINDOW = {wp.float32: 1e-3, wp.float64: 1e-6}

# One thread per ring does much serial work: small blocks spread a few thousand rings over all
# of a GPU's multiprocessors.
CUDA_BLOCK_DIM = 32

# fast_math acts on CUDA only (hardware sin, cos, sqrt and division); the CPU kernels round as written.
KERNEL_OPTIONS = {"enable_backward": False, "fast_math": True}

_POSITIVE = Field(float, low=0.0, low_open=True)
RING_SCHEMA = {
    "ring": {
        "sections": Field(int, low=3),
        "support": Field(str, choices=SUPPORTS),
        "motors": Field(int, low=1, required=False),
        "motor_layout": Field(str, choices=MOTOR_LAYOUTS, required=False),
    },
    "cable": {
        "pulley_radius_m": _POSITIVE,
        "wrap_angle_deg": Field(float, low=0.0, high=360.0),
        "capstan_mu": Field(float, low=0.0, high=MAX_CAPSTAN_MU),  # kernels/bounds.py says why
        "tension_max_n": Field(float, low=0.0, low_open=True, high=MAX_TENSION_N),
        # the fastest each motor's tension may change [N/s]; absent: no limit
        "tension_slew_n_per_s": Field(float, low=0.0, low_open=True, required=False, default=None),
        "grading": Field(str, choices=GRADINGS, required=False, default="uniform"),
        "design_capstan_mu": Field(float, low=0.0, high=MAX_CAPSTAN_MU, required=False),
        "pulley_radii_m": Field(list, required=False, default=[]),
    },
    "hinges": {
        "friction_nms": Field(float, low=0.0),
        "damper_nms": Field(float, low=0.0, required=False, default=0.0),
        "phi_min_deg": Field(float, low=0.0, high=90.0, low_open=True),
    },
    "integration": {"substeps": Field(int, low=1, high=MAX_SUBSTEPS)},  # kernels/bounds.py says why
}


def motors_of_layout(layout) -> int:
    """The number of motors an old-style `motor_layout` names: "one" 1, "two" 2 (and "M", the
    `motor_layout` of an M-motor ring, M)."""
    if isinstance(layout, str) and layout.isdecimal() and int(layout) >= 1:
        return int(layout)
    if layout not in MOTOR_LAYOUTS:
        raise ConfigError(
            f"motor_layout must be one of {', '.join(MOTOR_LAYOUTS)}, got {layout!r} (or give motors = M)"
        )
    return MOTOR_LAYOUTS.index(layout) + 1


def _accepts_motor_layout(cls):
    """RingParams(motor_layout="one" | "two"), the old keyword, sets motors (also through
    dataclasses.replace, where it wins over the motors copied from the original)."""
    init = cls.__init__

    @functools.wraps(init)
    def __init__(self, *args, motor_layout=None, **kwargs):
        if motor_layout is not None:
            kwargs["motors"] = motors_of_layout(motor_layout)
        init(self, *args, **kwargs)

    cls.__init__ = __init__
    return cls


@_accepts_motor_layout
@dataclass(frozen=True)
class RingParams:
    """What the ring adds to the section (assets/ring.toml). Checked on construction.

    motors: M motors (M divides N), motor m at vertical m N/M reeling its own cable over the
    N/M sections m N/M .. (m + 1) N/M - 1; M = N is a drive per section. The old keyword
    motor_layout = "one" | "two" is accepted for M = 1 | 2.
    grading: the pulley radii along each cable (r_i at the cable's i-th pulley counted from
    its motor): "uniform" r_p; "capstan" r_p exp(mu_design beta i), which cancels the capstan
    loss of a cable with mu_p = mu_design (design_capstan_mu, default capstan_mu): every hinge
    then gets r_p T; "custom" pulley_radii_m, 3 N/M values (repeated on every cable) or 3 N,
    in cable order top, diagonal, bottom per section. design_capstan_mu and pulley_radii_m
    are ignored by the other gradings. capstan_mu is the real cable's mu_p (per ring:
    make_ring_model's capstan_mu).
    hinge_damper_nms: a passive rotary damper at every V hinge (top, diagonal, bottom), viscous and
    in parallel with the hinge's friction: each hinge is braked by (friction + damper) phi'. The
    friction varies from ring to ring and hinge to hinge; the damper is the design's.
    """

    sections: int = 24
    support: str = "floating"
    motors: int = 1
    pulley_radius_m: float = 0.01
    wrap_angle_rad: float = math.pi / 2
    capstan_mu: float = 0.01
    tension_max_n: float = 5.0
    friction_nms: float = 0.001
    hinge_damper_nms: float = 0.0  # a passive rotary damper at every V hinge, beside its friction
    tension_slew_n_per_s: float | None = None  # the fastest a motor's tension may change; None: no limit
    phi_min_rad: float = math.radians(5.0)
    substeps: int = 2
    grading: str = "uniform"
    design_capstan_mu: float | None = None
    pulley_radii_m: tuple = ()

    def __post_init__(self):
        n = self.sections
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 3:
            raise ConfigError(f"sections must be an integer >= 3, got {n!r}")
        if self.support not in SUPPORTS:
            raise ConfigError(f"support must be one of {', '.join(SUPPORTS)}, got {self.support!r}")
        m = self.motors
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ConfigError(f"motors must be an integer >= 1, got {m!r}")
        if n % m:
            what = "an even number of sections" if m == 2 else f"a number of sections divisible by {m}"
            raise ConfigError(f"motors = {m} (evenly spaced, motor j at vertical j N/M) needs {what}, got {n}")
        for name in ("pulley_radius_m", "tension_max_n"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be finite and > 0, got {v!r}")
        if self.tension_max_n > MAX_TENSION_N:
            raise ConfigError(
                f"tension_max_n must be <= {MAX_TENSION_N:g} N (kernels/bounds.py), got {self.tension_max_n!r}"
            )
        for name in ("wrap_angle_rad", "capstan_mu", "friction_nms", "hinge_damper_nms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be finite and >= 0, got {v!r}")
        slew = self.tension_slew_n_per_s
        if slew is not None and (
            isinstance(slew, bool) or not isinstance(slew, (int, float)) or not (math.isfinite(slew) and slew > 0)
        ):
            raise ConfigError(f"tension_slew_n_per_s must be finite and > 0 (absent: no limit), got {slew!r}")
        if not (0.0 < self.phi_min_rad < math.pi / 2):
            raise ConfigError(f"phi_min must lie in (0, 90) deg, got {math.degrees(self.phi_min_rad):g} deg")
        try:
            check_substeps(self.substeps)
            check_capstan_mu(self.capstan_mu)
        except ValueError as err:
            raise ConfigError(str(err)) from None
        if self.grading not in GRADINGS:
            raise ConfigError(f"grading must be one of {', '.join(GRADINGS)}, got {self.grading!r}")
        mu_d = self.design_capstan_mu
        if mu_d is not None and not (isinstance(mu_d, (int, float)) and math.isfinite(mu_d) and mu_d >= 0):
            raise ConfigError(f"design_capstan_mu must be finite and >= 0, got {mu_d!r}")
        if mu_d is not None and mu_d > MAX_CAPSTAN_MU:
            raise ConfigError(f"design_capstan_mu must be <= {MAX_CAPSTAN_MU:g} (kernels/bounds.py), got {mu_d!r}")
        radii = tuple(float(r) for r in np.ravel(np.asarray(self.pulley_radii_m, dtype=np.float64)))
        object.__setattr__(self, "pulley_radii_m", radii)  # a tuple: the params stay hashable
        bad = [r for r in radii if not (math.isfinite(r) and r > 0)]
        if bad:
            raise ConfigError(f"pulley_radii_m must be finite and > 0, got {bad[0]!r}")
        if self.grading == "custom" and len(radii) not in (3 * n // m, 3 * n):
            raise ConfigError(
                f"grading 'custom' needs pulley_radii_m of 3 N/M = {3 * n // m} (one cable, "
                f"repeated) or 3 N = {3 * n} values, got {len(radii)}"
            )

    @property
    def num_motors(self) -> int:
        return self.motors

    @property
    def sections_per_motor(self) -> int:
        return self.sections // self.motors

    @property
    def motor_layout(self) -> str:
        """The old name: "one", "two", or the number of motors as a string."""
        return MOTOR_LAYOUTS[self.motors - 1] if self.motors <= len(MOTOR_LAYOUTS) else str(self.motors)

    @property
    def clamped(self) -> bool:
        return self.support == "clamped"


def load_ring(path: str | Path = RING_FILE, geometry=None) -> RingParams:
    """A ring file, every key checked, and the design against the section it is built of
    (`geometry`, default section.toml's: kernels.ring.model.check_design)."""
    params = _read_ring(path)
    from kernels.geometry import load_section
    from kernels.ring.model import check_design

    try:
        check_design(params, geometry or load_section(), str(path))
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return params


def _read_ring(path) -> RingParams:
    v = validate(read_toml(path), RING_SCHEMA, str(path))
    r, c, h = v["ring"], v["cable"], v["hinges"]
    try:
        if r["motors"] is not None and r["motor_layout"] is not None:
            raise ConfigError("give ring.motors or its old form ring.motor_layout, not both")
        motors = motors_of_layout(r["motor_layout"]) if r["motor_layout"] is not None else (r["motors"] or 1)
        return RingParams(
            sections=r["sections"],
            support=r["support"],
            motors=motors,
            pulley_radius_m=c["pulley_radius_m"],
            wrap_angle_rad=math.radians(c["wrap_angle_deg"]),
            capstan_mu=c["capstan_mu"],
            tension_max_n=c["tension_max_n"],
            tension_slew_n_per_s=c["tension_slew_n_per_s"],
            grading=c["grading"],
            design_capstan_mu=c["design_capstan_mu"],
            pulley_radii_m=tuple(c["pulley_radii_m"]),
            friction_nms=h["friction_nms"],
            hinge_damper_nms=h["damper_nms"],
            phi_min_rad=math.radians(h["phi_min_deg"]),
            substeps=v["integration"]["substeps"],
        )
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
