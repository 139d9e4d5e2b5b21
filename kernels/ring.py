"""The full ring truss, batched over many rings (docs/model.md section 2).

N sections close a ring: section k spans verticals k and k+1 (mod N). The synchronizing joints
keep the polygon equiangular, so section k always points along e_k = (cos 2 pi k/N, sin 2 pi k/N)
(z is the ring axis; the ring does not turn about it). Vertex k sits at
p_k = p_0 + sum_{j<k} w_j e_j with w_j = 2a sin(phi_j/2), and every rod endpoint is an explicit
function of q = (p_0, phi_0 .. phi_{N-1}); the V hinges fold outward, away from the axis.

Dynamics, per ring, in O(N): the ring is cut at vertical 0 into a serial chain of N bodies
(body k = vertical k and the six half rods of section k; every rod only translates, so each
body's kinetic energy is 1/2 [v_k; phidot_k]^T [[A I, b_k], [b_k^T, mu_k]] [v_k; phidot_k] in its
base velocity v_k and its fold rate). An articulated-body recursion (backward: 2 x 2
articulated inertias; forward: accelerations) solves the chain with the loop-closure force
Lambda at the cut as an unknown; the closure rows sum_k (w'_k phiddot_k + w''_k phidot_k^2) e_k = 0
then give Lambda from a 2 x 2 Schur complement. Near full deployment that 2 x 2 vanishes like
w'^2 (w' = a cos(phi/2)): it is solved by a pseudo-inverse that drops an eigenvalue below a
cut-off relative to the largest one and to the matrix's size far from straight, so a closure
row carried only by nearly straight sections is dropped instead of inverted (their widths hardly
move: the closure error is ~ a (pi - phi)^2 / 4 there). After every RK4 piece the closure is
restored by a Gauss-Newton projection of the free phi_k and its velocity rows by a least-norm
correction of phidot. A substep is cut into shorter pieces while a hinge turns fast (see
PIECE_TURN_RAD).

Events, found at the end of a piece and then placed: the piece is redone up to the first
crossing (quintic Hermite through both ends' phi, phidot, phiddot, then one Newton step from the
redone state), the event applied, and the piece finished from there.
- latch: a hinge reaching phi_d (within LATCH_ZONE_RAD) locks there for good; its latch time and
  rate are recorded. If the sections still free then lie in a closed half-plane of directions,
  the closure holds them straight: they latch with it as one group (same time, same rate, same
  `latch_group`), except an antipodal pair on the half-plane's edge, which keeps one degree of
  freedom.
- fold stop: a hinge reaching phi_min stops there (hard, plastic contact); it is released at the
  start of a piece when, freed, it would accelerate open.
Every lock is a perfectly plastic impact, where the hinges are: the velocities jump to the
momentum-consistent ones (the generalized momenta of the free coordinates are kept, the closure
holds; a floating ring keeps its linear momentum), then the locked hinge, at rest, is set onto
straight or the stop; the kinetic energy the event takes is accumulated in `impact_loss_j`.

The cables: M motors (M divides N), motor m at vertical m N/M reeling its own cable over sections
m N/M .. (m + 1) N/M - 1 (M = N: a drive per section); three pulleys per section (top, diagonal,
bottom), the tension falling by exp(-mu_p beta) at each. The hinge torque at the cable's i-th
pulley (counted from its motor) is r_i times the tension arriving there, r_i exp(-mu_p beta i) T,
so sum_k Q_k = T (a_top + a_bot + a_diag psi'(phi_k)) with those arms a at section k. The radii
are uniform (r_p), graded (r_p exp(mu_design beta i): every hinge gets r_p T when the real
cable's mu_p, which may differ per ring, is the design's) or given per pulley. The motor's work
is T times the cable it reels in, sum over its pulleys of r_i dtheta_i; with mu_p > 0 it exceeds
the hinges' work by the capstan loss.

A latch's record is bounded by the ring's state: its time lies in the control step that latched
it, and its rate is at most what the ring's energy allows (its kinetic energy at the step's
start plus the cable's work on the hinges since, less friction and impacts; see latch_record
and energy_scale). In float32 a hinge creeping into the latch zone, or whipped near straight
where the closure is ill-conditioned, would otherwise get a record after the episode or
thousands of rad/s.

In Newton's manner the data are plain: a `RingModel`, a `RingState`, a `RingControl`, and
`ring_step()` advancing every ring by one control period (capturable in a CUDA graph). Kernels
are built per (scalar type, N); one thread per ring, its per-section scratch in local memory.
"""

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from kernels.configfile import ASSETS_DIR, ConfigError, Field, read_toml, validate
from kernels.geometry import SectionGeometry

RING_FILE = ASSETS_DIR / "ring.toml"

SUPPORTS = ("floating", "clamped")
MOTOR_LAYOUTS = ("one", "two")  # the ring file's old names of motors = 1 and 2
GRADINGS = ("uniform", "capstan", "custom")

# hinge_mode values
MODE_FREE, MODE_LATCHED, MODE_STOPPED = 0, 1, 2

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
_EVENT_WINDOW = {wp.float32: 1e-3, wp.float64: 1e-6}

# One thread per ring does much serial work: small blocks spread a few thousand rings over all
# of a GPU's multiprocessors.
CUDA_BLOCK_DIM = 32

_KERNEL_OPTIONS = {"enable_backward": False, "fast_math": True}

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
        "capstan_mu": Field(float, low=0.0),
        "tension_max_n": _POSITIVE,
        "grading": Field(str, choices=GRADINGS, required=False, default="uniform"),
        "design_capstan_mu": Field(float, low=0.0, required=False),
        "pulley_radii_m": Field(list, required=False, default=[]),
    },
    "hinges": {
        "friction_nms": Field(float, low=0.0),
        "phi_min_deg": Field(float, low=0.0, high=90.0, low_open=True),
    },
    "integration": {"substeps": Field(int, low=1)},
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
    """

    sections: int = 24
    support: str = "floating"
    motors: int = 1
    pulley_radius_m: float = 0.01
    wrap_angle_rad: float = math.pi / 2
    capstan_mu: float = 0.01
    tension_max_n: float = 5.0
    friction_nms: float = 0.001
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
        for name in ("wrap_angle_rad", "capstan_mu", "friction_nms"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be finite and >= 0, got {v!r}")
        if not (0.0 < self.phi_min_rad < math.pi / 2):
            raise ConfigError(f"phi_min must lie in (0, 90) deg, got {math.degrees(self.phi_min_rad):g} deg")
        s = self.substeps
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 1:
            raise ConfigError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if self.grading not in GRADINGS:
            raise ConfigError(f"grading must be one of {', '.join(GRADINGS)}, got {self.grading!r}")
        mu_d = self.design_capstan_mu
        if mu_d is not None and not (isinstance(mu_d, (int, float)) and math.isfinite(mu_d) and mu_d >= 0):
            raise ConfigError(f"design_capstan_mu must be finite and >= 0, got {mu_d!r}")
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


def load_ring(path: str | Path = RING_FILE) -> RingParams:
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
            grading=c["grading"],
            design_capstan_mu=c["design_capstan_mu"],
            pulley_radii_m=tuple(c["pulley_radii_m"]),
            friction_nms=h["friction_nms"],
            phi_min_rad=math.radians(h["phi_min_deg"]),
            substeps=v["integration"]["substeps"],
        )
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


# --- geometry on the host (numpy) --------------------------------------------------------
def section_directions(n: int) -> np.ndarray:
    """e_k, the direction of section k from vertical k to vertical k+1: shape (n, 2)."""
    theta = 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def pulley_index(params: RingParams) -> np.ndarray:
    """i, the place of each pulley on its cable counted from the motor: shape (N, 3), top,
    diagonal, bottom (motor m's first section is m N/M; its top pulley is i = 0)."""
    position = np.arange(params.sections) % params.sections_per_motor
    return 3 * position[:, None] + np.arange(3)[None, :]


def cable_layout(params: RingParams, capstan_mu=None) -> tuple[np.ndarray, np.ndarray]:
    """(motor index per section (N,), tension factor per pulley (N, 3): top, diagonal, bottom).

    The factor is the tension arriving at the pulley over the motor's: exp(-mu_p beta i) at the
    cable's i-th pulley counted from its motor; mu_p the real cable's (default the ring file's;
    an array of shape (R,) gives factors (R, N, 3)).
    """
    motor = (np.arange(params.sections) // params.sections_per_motor).astype(np.int32)
    mu = params.capstan_mu if capstan_mu is None else np.asarray(capstan_mu, dtype=np.float64)
    mu = np.asarray(mu, dtype=np.float64)[..., None, None]
    return motor, np.exp(-mu * params.wrap_angle_rad * pulley_index(params))


def pulley_radii(params: RingParams) -> np.ndarray:
    """The radius of every pulley [m], shape (N, 3), top, diagonal, bottom (RingParams.grading)."""
    n, m = params.sections, params.motors
    if params.grading == "capstan":
        mu_d = params.capstan_mu if params.design_capstan_mu is None else params.design_capstan_mu
        return params.pulley_radius_m * np.exp(mu_d * params.wrap_angle_rad * pulley_index(params))
    if params.grading == "custom":
        radii = np.asarray(params.pulley_radii_m, dtype=np.float64)
        return np.tile(radii, m if radii.size < 3 * n else 1).reshape(n, 3)
    return np.full((n, 3), params.pulley_radius_m)


def cable_arms_m(params: RingParams, capstan_mu=None) -> np.ndarray:
    """The hinge torque per unit motor tension at every pulley, r_i exp(-mu_p beta i) [m]:
    shape (N, 3), or (R, N, 3) for per-ring mu_p (capstan_mu of shape (R,))."""
    return pulley_radii(params) * cable_layout(params, capstan_mu)[1]


def friction_scatter_nms(nominal_nms, sections: int, scatter: float, seed=0) -> np.ndarray:
    """Per-hinge friction [N m s], shape (R, N, 3): a nominal per ring (scalar or (R,)) times a
    factor uniform in [1 - scatter, 1 + scatter] drawn per hinge (numpy's default_rng(seed);
    seed may also be a numpy Generator). Training and evaluation draw the same rings from the
    same seed."""
    nominal = np.atleast_1d(np.asarray(nominal_nms, dtype=np.float64))
    if nominal.ndim != 1 or not np.all(np.isfinite(nominal) & (nominal >= 0.0)):
        raise ValueError(f"nominal_nms must be a finite value >= 0 or one per ring, got {nominal_nms!r}")
    if not (math.isfinite(scatter) and 0.0 <= scatter < 1.0):
        raise ValueError(f"scatter must lie in [0, 1), got {scatter!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    factor = rng.uniform(1.0 - scatter, 1.0 + scatter, (nominal.size, int(sections), 3))
    return nominal[:, None, None] * factor


def regular_base_m(geometry: SectionGeometry, params: RingParams, phi_rad) -> np.ndarray:
    """Vertex 0 of the regular ring at fold angle phi, centred on the axis: (-w/2, -w/(2 tan(pi/N)))."""
    w = 2.0 * geometry.horizontal_half_m * np.sin(0.5 * np.asarray(phi_rad, dtype=np.float64))
    return np.stack([-0.5 * w, -0.5 * w / math.tan(math.pi / params.sections)], axis=-1)


def ring_vertices(geometry: SectionGeometry, params: RingParams, phi_k, p0) -> np.ndarray:
    """In-plane positions of the verticals, p_k = p_0 + sum_{j<k} w_j e_j: shape (..., N + 1, 2).

    The last row is the chain's end, vertical N = vertical 0 when the ring is closed.
    """
    phi = np.asarray(phi_k, dtype=np.float64)
    w = 2.0 * geometry.horizontal_half_m * np.sin(0.5 * phi)
    steps = w[..., None] * section_directions(params.sections)
    p0 = np.broadcast_to(np.asarray(p0, dtype=np.float64), phi.shape[:-1] + (2,))
    return np.concatenate([p0[..., None, :], p0[..., None, :] + np.cumsum(steps, axis=-2)], axis=-2)


RING_ROD_NAMES = (
    "vertical",
    "top_left",
    "top_right",
    "bottom_left",
    "bottom_right",
    "diagonal_lower",
    "diagonal_upper",
)


def ring_rod_endpoints(geometry: SectionGeometry, params: RingParams, phi_k, p0) -> np.ndarray:
    """Every rod's endpoints in the global frame, shape (..., N * 7, 2, 3) [m].

    Section k contributes 7 rods in RING_ROD_NAMES order, its left vertical (vertical k) first,
    so each shared vertical appears once. z is the ring axis; verticals stand from z = 0 to h;
    the diagonal of section k runs from vertical k at z = 0 to vertical k+1 at z = h.
    """
    a, b, h = geometry.horizontal_half_m, geometry.diagonal_half_m, geometry.height_m
    n = params.sections
    phi = np.asarray(phi_k, dtype=np.float64)
    if phi.shape[-1:] != (n,):
        raise ValueError(f"phi_k must have {n} values per ring (last axis), got shape {phi.shape}")
    verts = ring_vertices(geometry, params, phi, p0)
    left, right = verts[..., :-1, :], verts[..., 1:, :]
    e = section_directions(n)
    inward = np.stack([-e[:, 1], e[:, 0]], axis=-1)  # toward the ring axis
    w = 2.0 * a * np.sin(0.5 * phi)
    mid = 0.5 * (left + right)
    hinge = mid - (a * np.cos(0.5 * phi))[..., None] * inward
    diag = mid - np.sqrt(np.maximum(b * b - (w * w + h * h) / 4.0, 0.0))[..., None] * inward

    def at(xy, z):
        return np.concatenate([xy, np.full(xy.shape[:-1] + (1,), float(z))], axis=-1)

    a0, b0, a1, b1 = at(left, 0.0), at(left, h), at(right, 0.0), at(right, h)
    ht, hb, hd = at(hinge, h), at(hinge, 0.0), at(diag, 0.5 * h)
    rods = [(a0, b0), (b0, ht), (ht, b1), (a0, hb), (hb, a1), (a0, hd), (hd, b1)]
    out = np.stack([np.stack(r, axis=-2) for r in rods], axis=-3)  # (..., N, 7, 2, 3)
    return out.reshape(out.shape[:-4] + (n * len(RING_ROD_NAMES), 2, 3))


def ring_rod_masses(geometry: SectionGeometry, params: RingParams) -> np.ndarray:
    """Mass of every rod of ring_rod_endpoints, shape (N * 7,) [kg]."""
    mh, md, mv = geometry.horizontal_half_mass_kg, geometry.diagonal_half_mass_kg, geometry.vertical_mass_kg
    return np.tile([mv, mh, mh, mh, mh, md, md], params.sections)


# --- kernels -----------------------------------------------------------------------------
@functools.cache
def _build(dtype, n: int):
    """Warp struct, functions and kernels of an N-section ring for one scalar type."""
    vec = wp.types.vector(length=n, dtype=dtype)
    ivec = wp.types.vector(length=n, dtype=wp.int32)
    vec2 = wp.types.vector(length=2, dtype=dtype)
    vec3 = wp.types.vector(length=3, dtype=dtype)
    half_n = n // 2

    @wp.struct
    class Params:
        a: dtype  # horizontal half length [m]
        h: dtype  # section height [m]
        k_diag: dtype  # b^2 - h^2/4 - a^2, precomputed in float64 (see section.py)
        m_h: dtype  # horizontal half rod mass [kg]
        m_d: dtype  # diagonal half rod mass [kg]
        m_body: dtype  # one vertical + the section's six half rods [kg]
        phi_latch: dtype
        phi_min: dtype
        dt_sub: dtype
        control_dt: dtype
        substeps: int
        clamped: int
        latch_at: dtype  # phi_latch - LATCH_ZONE_RAD: a hinge this straight latches [rad]
        cut_w: dtype  # eigenvalue cut-offs (CLOSURE_CUT) of the closure solve: relative
        floor_w: dtype  # and absolute, at its scale far from straight a^2 / m_body [1/kg]
        cut_g: dtype  # of the closure projection: relative
        floor_g: dtype  # and absolute, at its scale a^2 [m^2]
        event_window: dtype  # crossings this close after the first one happen with it [s]
        refine_zone: dtype  # pi - phi below which a substep may be cut finer [rad]
        refine_step: dtype  # largest angle a hinge may turn in one piece there [rad]
        piece_turn: dtype  # largest angle a hinge may turn in one piece elsewhere [rad]
        energy_tol: dtype  # ENERGY_TOL
        tension_max: dtype
        per_motor: int  # N / M: motor m drives sections m N/M .. (m + 1) N/M - 1
        ex: vec  # section directions
        ey: vec
        r_hb: vec  # top + bottom pulley radii [m]
        r_d: vec  # diagonal pulley radius [m]

    @wp.struct
    class Loads:
        """What drives and brakes the hinges during one control step, per section."""

        tension: vec  # tension at the section's cable's motor [N]
        arm_hb: vec  # hinge torque per unit motor tension, top + bottom: r_i exp(-mu_p beta i) [m]
        arm_d: vec  # at the diagonal hinge [m]
        ch: vec  # viscous friction, top + bottom hinges [N m s]
        cd: vec  # diagonal hinge [N m s]

    zero = dtype(0.0)
    one = dtype(1.0)
    half = dtype(0.5)
    tiny = dtype(1e-280 if dtype == wp.float64 else 1e-30)

    @wp.func
    def loads_of(
        i: int,
        command: wp.array2d(dtype=dtype),
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        p: Params,
    ):
        """Ring i's loads for this step: each section's motor tension T = clip(a, 0, 1) T_max
        (a cable can only pull), its cable arms and friction."""
        ld = Loads()
        for k in range(n):
            ld.tension[k] = wp.clamp(command[i, k // p.per_motor], zero, one) * p.tension_max
            ld.arm_hb[k] = cable_terms[i, k, 0]
            ld.arm_d[k] = cable_terms[i, k, 1]
            ld.ch[k] = friction_nms[i, k, 0] + friction_nms[i, k, 2]
            ld.cd[k] = friction_nms[i, k, 1]
        return ld

    @wp.func
    def section_terms(phi: dtype, p: Params):
        """Width and its derivatives, the body's coupling b (along e, along the inward normal),
        its own inertia mu, their derivatives in phi, and psi'."""
        s = wp.sin(half * phi)
        c = wp.cos(half * phi)
        w = dtype(2.0) * p.a * s
        w1 = p.a * c
        w2 = -half * p.a * s
        g2 = p.k_diag + p.a * p.a * c * c  # (radial offset of the diagonal hinge)^2
        ig = one / wp.sqrt(g2)
        d = wp.sqrt(w * w + p.h * p.h)
        q = w * w1 * ig  # d(-g)/dphi * 4 = w w' / g
        dq = (w1 * w1 + w * w2) * ig + dtype(0.25) * q * q * ig
        m_e = dtype(2.0) * p.m_h + p.m_d
        b_e = m_e * w1
        b_n = p.m_h * p.a * s + dtype(0.25) * p.m_d * q
        db_e = m_e * w2
        db_n = half * p.m_h * p.a * c + dtype(0.25) * p.m_d * dq
        third = one / dtype(3.0)
        mu = dtype(2.0) * third * p.m_h * (half * p.a * p.a + dtype(1.5) * w1 * w1)
        mu = mu + third * p.m_d * (dtype(2.0) * w1 * w1 + dtype(0.125) * q * q)
        dmu = dtype(2.0) * p.m_h * w1 * w2 + third * p.m_d * (dtype(4.0) * w1 * w2 + dtype(0.25) * q * dq)
        dpsi = q / d
        return w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi

    @wp.func
    def pinv_solve(sxx: dtype, sxy: dtype, syy: dtype, r: vec2, cut: dtype, floor: dtype) -> vec2:
        """x = S^+ r for a symmetric positive semi-definite 2 x 2 S; eigenvalues below cut times
        the largest, or below floor (rounding noise at the physical scale), count as zero."""
        tr = sxx + syy
        if tr <= tiny or tr <= floor:
            return vec2(zero, zero)
        det = sxx * syy - sxy * sxy
        dd = wp.sqrt(dtype(0.25) * (sxx - syy) * (sxx - syy) + sxy * sxy)
        l1 = half * tr + dd
        if l1 <= floor:
            return vec2(zero, zero)
        l2 = det / l1
        if l2 > cut * l1 and l2 > floor:
            return vec2((syy * r[0] - sxy * r[1]) / det, (sxx * r[1] - sxy * r[0]) / det)
        ux = sxy
        uy = l1 - sxx
        vx = l1 - syy
        vy = sxy
        if vx * vx + vy * vy > ux * ux + uy * uy:
            ux = vx
            uy = vy
        nn = ux * ux + uy * uy
        if nn <= zero:
            return vec2(zero, zero)
        coef = (ux * r[0] + uy * r[1]) / (nn * l1)
        return vec2(coef * ux, coef * uy)

    @wp.func
    def solve(phi: vec, phid: vec, lock: ivec, momentum: int, tin: vec, ld: Loads, f_base: vec2, p: Params):
        """Articulated-body solve of the chain with its loop closed.

        momentum == 0: accelerations (phiddot, base acceleration) under the cable, friction and
        velocity terms; also the powers (hinge torques, friction, motor) and Lambda [N].
        momentum == 1: velocities from generalized momenta `tin` (per hinge) and `f_base` (total
        linear momentum), no velocity terms: an M-orthogonal projection onto the closure and the
        locks (a plastic impact). Locked coordinates get zero.
        """
        ixx = zero
        ixy = zero
        iyy = zero
        bpx = zero
        bpy = zero
        pxx = one  # d(bias)/d(Lambda): the cut's force Lambda enters at the chain's end
        pxy = zero
        pyx = zero
        pyy = one
        ux_ = vec()
        uy_ = vec()
        inv_d = vec()
        u0 = vec()
        rx_ = vec()
        ry_ = vec()
        sw = vec()
        cw = vec()
        pw_hinge = zero
        pw_fric = zero
        pw_motor = zero
        for kk in range(n):
            k = n - 1 - kk
            if lock[k] != 0:
                ixx = ixx + p.m_body
                iyy = iyy + p.m_body
                continue
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(phi[k], p)
            ex = p.ex[k]
            ey = p.ey[k]
            vk = phid[k]
            vv = zero
            tau = zero
            if momentum == 0:
                vv = vk * vk
                tq = ld.tension[k] * (ld.arm_hb[k] + ld.arm_d[k] * dpsi)
                fr = ld.ch[k] + ld.cd[k] * dpsi * dpsi
                tau = tq - fr * vk
                pw_hinge = pw_hinge + tq * vk
                pw_fric = pw_fric + fr * vv
                # the motor reels in r_i dtheta_i at every pulley
                pw_motor = pw_motor + ld.tension[k] * (p.r_hb[k] + p.r_d[k] * dpsi) * vk
            else:
                tau = tin[k]
            sx = w1 * ex
            sy = w1 * ey
            cwk = w2 * vv
            cx = cwk * ex
            cy = cwk * ey
            bx = b_e * ex - b_n * ey  # inward normal = (-ey, ex)
            by = b_e * ey + b_n * ex
            btx = vv * (db_e * ex - db_n * ey)
            bty = vv * (db_e * ey + db_n * ex)
            isx = ixx * sx + ixy * sy
            isy = ixy * sx + iyy * sy
            dk = one / (mu + sx * isx + sy * isy)
            uxk = bx + isx
            uyk = by + isy
            icx = ixx * cx + ixy * cy
            icy = ixy * cx + iyy * cy
            uk = tau - half * dmu * vv - (sx * (icx + bpx) + sy * (icy + bpy))
            rxk = pxx * sx + pyx * sy
            ryk = pxy * sx + pyy * sy
            bpx = bpx + icx + btx + uxk * uk * dk
            bpy = bpy + icy + bty + uyk * uk * dk
            pxx = pxx - uxk * rxk * dk
            pxy = pxy - uxk * ryk * dk
            pyx = pyx - uyk * rxk * dk
            pyy = pyy - uyk * ryk * dk
            ixx = ixx + p.m_body - uxk * uxk * dk
            ixy = ixy - uxk * uyk * dk
            iyy = iyy + p.m_body - uyk * uyk * dk
            ux_[k] = uxk
            uy_[k] = uyk
            inv_d[k] = dk
            u0[k] = uk
            rx_[k] = rxk
            ry_[k] = ryk
            sw[k] = w1
            cw[k] = cwk
        # base: vertex 0 takes f_base + Lambda; clamped, it does not move
        a0x = zero
        a0y = zero
        x0xx = zero
        x0xy = zero
        x0yx = zero
        x0yy = zero
        if p.clamped == 0:
            idet = one / (ixx * iyy - ixy * ixy)
            jxx = iyy * idet
            jxy = -ixy * idet
            jyy = ixx * idet
            fx = f_base[0] - bpx
            fy = f_base[1] - bpy
            a0x = jxx * fx + jxy * fy
            a0y = jxy * fx + jyy * fy
            x0xx = jxx * (one - pxx) - jxy * pyx
            x0xy = -jxx * pxy + jxy * (one - pyy)
            x0yx = jxy * (one - pxx) - jyy * pyx
            x0yy = -jxy * pxy + jyy * (one - pyy)
        ax = a0x
        ay = a0y
        xxx = x0xx
        xxy = x0xy
        xyx = x0yx
        xyy = x0yy
        wxx = zero  # sum_k s_k y_k^T = d(a_N - a_0)/d(Lambda)
        wxy = zero
        wyx = zero
        wyy = zero
        for k in range(n):
            if lock[k] != 0:
                u0[k] = zero
                rx_[k] = zero
                ry_[k] = zero
                continue
            ex = p.ex[k]
            ey = p.ey[k]
            sx = sw[k] * ex
            sy = sw[k] * ey
            f = (u0[k] - (ux_[k] * ax + uy_[k] * ay)) * inv_d[k]
            yx = -(rx_[k] + xxx * ux_[k] + xyx * uy_[k]) * inv_d[k]
            yy = -(ry_[k] + xxy * ux_[k] + xyy * uy_[k]) * inv_d[k]
            ax = ax + sx * f + cw[k] * ex
            ay = ay + sy * f + cw[k] * ey
            xxx = xxx + sx * yx
            xxy = xxy + sx * yy
            xyx = xyx + sy * yx
            xyy = xyy + sy * yy
            wxx = wxx + sx * yx
            wxy = wxy + sx * yy
            wyx = wyx + sy * yx
            wyy = wyy + sy * yy
            u0[k] = f
            rx_[k] = yx
            ry_[k] = yy
        # closure: a_N - a_0 = (ax - a0x, ay - a0y) + W Lambda = 0; -W is positive semi-definite
        sxy = -half * (wxy + wyx)
        lam = pinv_solve(-wxx, sxy, -wyy, vec2(ax - a0x, ay - a0y), p.cut_w, p.floor_w)
        out = vec()
        for k in range(n):
            out[k] = u0[k] + rx_[k] * lam[0] + ry_[k] * lam[1]
        base = vec2(zero, zero)
        if p.clamped == 0:
            base = vec2(a0x + x0xx * lam[0] + x0xy * lam[1], a0y + x0yx * lam[0] + x0yy * lam[1])
        return out, base, vec3(pw_hinge, pw_fric, pw_motor), lam

    @wp.func
    def momenta(phi: vec, phid: vec, v0: vec2, p: Params):
        """Generalized momenta dT/dphidot_k, total linear momentum and kinetic energy."""
        vx = v0[0]
        vy = v0[1]
        lx = vec()
        ly = vec()
        sw = vec()
        pm = vec()
        ke = zero
        for k in range(n):
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(phi[k], p)
            ex = p.ex[k]
            ey = p.ey[k]
            bx = b_e * ex - b_n * ey
            by = b_e * ey + b_n * ex
            vk = phid[k]
            lx[k] = p.m_body * vx + bx * vk
            ly[k] = p.m_body * vy + by * vk
            bv = bx * vx + by * vy
            pm[k] = bv + mu * vk
            ke = ke + half * (p.m_body * (vx * vx + vy * vy) + mu * vk * vk) + vk * bv
            sw[k] = w1
            vx = vx + w1 * ex * vk
            vy = vy + w1 * ey * vk
        sx = zero
        sy = zero
        for kk in range(n):
            k = n - 1 - kk
            pm[k] = pm[k] + sw[k] * (p.ex[k] * sx + p.ey[k] * sy)
            sx = sx + lx[k]
            sy = sy + ly[k]
        return pm, vec2(sx, sy), ke

    @wp.func
    def closure_gap(phi: vec, p: Params) -> vec2:
        gx = zero
        gy = zero
        for k in range(n):
            w = dtype(2.0) * p.a * wp.sin(half * phi[k])
            gx = gx + w * p.ex[k]
            gy = gy + w * p.ey[k]
        return vec2(gx, gy)

    @wp.func
    def project(phi: vec, phid: vec, lock: ivec, lock_v: ivec, passes: int, p: Params):
        """Gauss-Newton onto sum_k w_k e_k = 0 over the phi_k free in `lock`; with the last pass,
        the least-norm correction of the velocity rows over those free in `lock_v` (at that
        pass's angles: the last correction is far below the next piece's drift)."""
        x = phi
        v = phid
        for it in range(passes):
            last = it == passes - 1
            gx = zero
            gy = zero
            sxx = zero
            sxy = zero
            syy = zero
            hx = zero
            hy = zero
            txx = zero
            txy = zero
            tyy = zero
            sw = vec()
            for k in range(n):
                w1 = p.a * wp.cos(half * x[k])
                sw[k] = w1
                w = dtype(2.0) * p.a * wp.sin(half * x[k])
                ex = p.ex[k]
                ey = p.ey[k]
                gx = gx + w * ex
                gy = gy + w * ey
                ww = w1 * w1
                if lock[k] == 0:
                    sxx = sxx + ww * ex * ex
                    sxy = sxy + ww * ex * ey
                    syy = syy + ww * ey * ey
                if last and lock_v[k] == 0:
                    hx = hx + w1 * ex * v[k]
                    hy = hy + w1 * ey * v[k]
                    txx = txx + ww * ex * ex
                    txy = txy + ww * ex * ey
                    tyy = tyy + ww * ey * ey
            lam = pinv_solve(sxx, sxy, syy, vec2(gx, gy), p.cut_g, p.floor_g)
            lamv = vec2(zero, zero)
            if last:
                lamv = pinv_solve(txx, txy, tyy, vec2(hx, hy), p.cut_g, p.floor_g)
            for k in range(n):
                if lock[k] == 0:
                    x[k] = x[k] - sw[k] * (p.ex[k] * lam[0] + p.ey[k] * lam[1])
                if last and lock_v[k] == 0:
                    v[k] = v[k] - sw[k] * (p.ex[k] * lamv[0] + p.ey[k] * lamv[1])
        return x, v

    @wp.func
    def quintic(th: dtype, x0: dtype, hv0: dtype, hha0: dtype, x1: dtype, hv1: dtype, hha1: dtype):
        """Quintic Hermite through both ends' (phi, h phidot, h^2 phiddot): value and d/dtheta."""
        t2 = th * th
        t3 = t2 * th
        t4 = t3 * th
        t5 = t4 * th
        val = (one - dtype(10.0) * t3 + dtype(15.0) * t4 - dtype(6.0) * t5) * x0
        val = val + (th - dtype(6.0) * t3 + dtype(8.0) * t4 - dtype(3.0) * t5) * hv0
        val = val + half * (t2 - dtype(3.0) * t3 + dtype(3.0) * t4 - t5) * hha0
        val = val + half * (t3 - dtype(2.0) * t4 + t5) * hha1
        val = val + (dtype(7.0) * t4 - dtype(4.0) * t3 - dtype(3.0) * t5) * hv1
        val = val + (dtype(10.0) * t3 - dtype(15.0) * t4 + dtype(6.0) * t5) * x1
        der = dtype(30.0) * (t4 - dtype(2.0) * t3 + t2) * (x1 - x0)
        der = der + (one - dtype(18.0) * t2 + dtype(32.0) * t3 - dtype(15.0) * t4) * hv0
        der = der + half * (dtype(2.0) * th - dtype(9.0) * t2 + dtype(12.0) * t3 - dtype(5.0) * t4) * hha0
        der = der + half * (dtype(3.0) * t2 - dtype(8.0) * t3 + dtype(5.0) * t4) * hha1
        der = der + (dtype(28.0) * t3 - dtype(12.0) * t2 - dtype(15.0) * t4) * hv1
        return val, der

    @wp.func
    def crossing(x0: dtype, v0: dtype, a0: dtype, x1: dtype, v1: dtype, a1: dtype, h: dtype, target: dtype):
        """Time into the step of length h at which the quintic Hermite through both ends meets
        target, and the rate there."""
        th = wp.clamp((target - x0) / (x1 - x0), zero, one)
        hv0 = h * v0
        hv1 = h * v1
        hha0 = h * h * a0
        hha1 = h * h * a1
        for it in range(5):
            val, der = quintic(th, x0, hv0, hha0, x1, hv1, hha1)
            if der != zero:
                th = wp.clamp(th - (val - target) / der, zero, one)
        val, der = quintic(th, x0, hv0, hha0, x1, hv1, hha1)
        return th * h, der / h

    @wp.func
    def latch_record(tau: dtype, vel: dtype, acc: dtype, room: dtype, ke: dtype, p: Params):
        """A hinge met the zone's edge at tau (into the segment) at rate vel, accelerating at acc,
        the ring holding kinetic energy ke: its latch time and rate, extrapolated on to straight
        under uniform acceleration when that arrives within the control step (room: the step's
        time left at the segment's start). The rate gained there is at most what the ring's
        whole kinetic energy would give the section alone (mu at the edge; near straight the
        accelerations are ill-conditioned). Otherwise (a hinge that creeps in, or stops inside
        the zone) the record is the edge's: never outside the step (a slow hinge's Newton step
        onto the edge can overshoot it)."""
        t_edge = wp.clamp(tau, zero, room)
        if vel > zero:
            zone = p.phi_latch - p.latch_at
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(p.latch_at, p)
            gain = wp.min(dtype(2.0) * acc * zone, dtype(2.0) * ke / mu)
            v_pi = wp.sqrt(wp.max(vel * vel + gain, zero))
            if v_pi > zero:
                t_pi = t_edge + dtype(2.0) * zone / (vel + v_pi)
                if t_pi <= room:
                    return t_pi, v_pi
        return t_edge, wp.max(vel, zero)

    @wp.func
    def energy_scale(x: vec, v: vec, vb: vec2, x0: vec, v0: vec, vb0: vec2, net_work: dtype, p: Params):
        """(1, or less where the state (x, v) holds more kinetic energy than the ring had at the
        control step's start (x0, v0) plus the net work since (the cable's on the hinges less
        friction and impact losses), with ENERGY_TOL slack: the factor that brings its rates
        back; the kinetic energy so bounded). Near straight the closure is ill-conditioned and
        in float32 a piece can whip the last free hinges far faster than the energy the ring
        has; their latch record is then scaled down to it."""
        pm0, mom0, ke0 = momenta(x0, v0, vb0, p)
        pm, mom, ke = momenta(x, v, vb, p)
        allowed = wp.max(ke0 + net_work, zero) * (one + p.energy_tol)
        if ke > allowed and ke > tiny:
            return wp.sqrt(allowed / ke), allowed
        return one, ke

    @wp.func
    def half_plane(mode: ivec):
        """Do the unlatched sections lie in a closed half-plane of directions?

        Returns (0, -1, -1): no; (1, -1, -1): in an open half-plane (all must be straight);
        (2, i, j): on the closed half-plane bounded by the antipodal pair i, j (the others must be).
        """
        first = int(-1)
        last = int(-1)
        gmax = int(0)
        gstart = int(-1)
        for k in range(n):
            if mode[k] != 1:
                if first < 0:
                    first = k
                else:
                    if k - last > gmax:
                        gmax = k - last
                        gstart = last
                last = k
        if first < 0:
            return int(0), int(-1), int(-1)
        if first + n - last > gmax:
            gmax = first + n - last
            gstart = last
        if 2 * gmax > n:
            return int(1), int(-1), int(-1)
        if 2 * gmax == n:
            return int(2), gstart, (gstart + half_n) % n
        return int(0), int(-1), int(-1)

    @wp.func
    def locks_of(mode: ivec) -> ivec:
        lock = ivec()
        for k in range(n):
            if mode[k] != 0:
                lock[k] = 1
        return lock

    @wp.func
    def release_stopped(x: vec, v: vec, mode: ivec, ld: Loads, p: Params) -> ivec:
        """The hinge modes with the stopped hinges that, freed, would open released."""
        out = mode
        n_stopped = int(0)
        for k in range(n):
            if mode[k] == 2:
                n_stopped = n_stopped + 1
        if n_stopped > 0:
            only_latched = ivec()
            for k in range(n):
                if mode[k] == 1:
                    only_latched[k] = 1
            acc, ab, pw, lam = solve(x, v, only_latched, 0, vec(), ld, vec2(zero, zero), p)
            for k in range(n):
                if mode[k] == 2 and acc[k] > zero:
                    out[k] = 0
        return out

    @wp.func
    def rk4(x: vec, v: vec, pb: vec2, vb: vec2, lock: ivec, h: dtype, ld: Loads, p: Params):
        """One classical RK4 step of (phi, phidot, base position, base velocity, works)."""
        nothing = vec()
        no_force = vec2(zero, zero)
        hh = half * h
        k1a, k1b, k1p, lam1 = solve(x, v, lock, 0, nothing, ld, no_force, p)
        x2 = x + hh * v
        v2 = v + hh * k1a
        k2a, k2b, k2p, lam2 = solve(x2, v2, lock, 0, nothing, ld, no_force, p)
        x3 = x + hh * v2
        v3 = v + hh * k2a
        k3a, k3b, k3p, lam3 = solve(x3, v3, lock, 0, nothing, ld, no_force, p)
        x4 = x + h * v3
        v4 = v + h * k3a
        k4a, k4b, k4p, lam4 = solve(x4, v4, lock, 0, nothing, ld, no_force, p)
        sixth = h / dtype(6.0)
        xn = x + sixth * (v + dtype(2.0) * (v2 + v3) + v4)
        vn = v + sixth * (k1a + dtype(2.0) * (k2a + k3a) + k4a)
        vb2 = vb + hh * k1b
        vb3 = vb + hh * k2b
        vb4 = vb + h * k3b
        pbn = pb + sixth * (vb + dtype(2.0) * (vb2 + vb3) + vb4)
        vbn = vb + sixth * (k1b + dtype(2.0) * (k2b + k3b) + k4b)
        wk = sixth * (k1p + dtype(2.0) * (k2p + k3p) + k4p)
        return xn, vn, pbn, vbn, wk, k1a

    @wp.kernel(module="unique", module_options=_KERNEL_OPTIONS)
    def step_kernel(
        p: Params,
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        command: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
        tension_n: wp.array2d(dtype=dtype),
        base_pos_m: wp.array(dtype=vec2),
        base_vel_m_s: wp.array(dtype=vec2),
        motor_work_j: wp.array(dtype=dtype),
        hinge_work_j: wp.array(dtype=dtype),
        friction_loss_j: wp.array(dtype=dtype),
        impact_loss_j: wp.array(dtype=dtype),
        step_count: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        steps_done = step_count[i]
        step_count[i] = steps_done + 1
        ld = loads_of(i, command, friction_nms, cable_terms, p)
        x = vec()
        v = vec()
        mode = ivec()
        n_locked = int(0)
        for k in range(n):
            x[k] = phi_rad[i, k]
            v[k] = phidot_rad_s[i, k]
            mode[k] = hinge_mode[i, k]
            tension_n[i, k] = ld.tension[k] * cable_terms[i, k, 2]  # arriving at the top pulley
            if mode[k] == 1:
                n_locked = n_locked + 1
        if n_locked == n:
            return
        pb = base_pos_m[i]
        vb = base_vel_m_s[i]
        work = vec3(zero, zero, zero)
        impact = zero
        nothing = vec()
        no_force = vec2(zero, zero)
        t0 = dtype(steps_done) * p.control_dt
        t_step_end = t0 + p.control_dt
        # the step's start, for the energy bound of latch records
        x_start = x
        v_start = v
        vb_start = vb
        for sub in range(p.substeps):
            # shorter pieces while a hinge turns fast (PIECE_TURN_RAD)
            done = zero
            pieces = int(0)
            last = int(0)
            while last == 0:
                h_piece = p.dt_sub - done
                last = 1
                rate = zero  # the fastest free hinge's angle rate over its allowed turn per piece
                for k in range(n):
                    if mode[k] == 0:
                        turn = p.piece_turn
                        if p.phi_latch - x[k] < p.refine_zone:
                            turn = p.refine_step
                        rate = wp.max(rate, wp.abs(v[k]) / turn)
                if rate * h_piece > one and pieces < MAX_PIECES:
                    h_cut = wp.max(one / rate, p.dt_sub / dtype(MAX_PIECES))
                    if done + dtype(1.5) * h_cut < p.dt_sub:
                        h_piece = h_cut
                        last = 0
                pieces = pieces + 1
                t_sub = t0 + dtype(sub) * p.dt_sub + done
                mode = release_stopped(x, v, mode, ld, p)
                lock = locks_of(mode)
                # Segment 0 spans the piece; at an event it is redone up to the first event and
                # segment 1 finishes the piece (its own events are placed by interpolation only).
                rem = h_piece
                t_in = zero
                for seg in range(2):
                    xn, vn, pbn, vbn, wk, k1a = rk4(x, v, pb, vb, lock, rem, ld, p)
                    n_event = int(0)
                    for k in range(n):
                        if mode[k] == 0 and (xn[k] >= p.latch_at or xn[k] < p.phi_min):
                            n_event = n_event + 1
                    if n_event == 0:
                        x, v = project(xn, vn, lock, lock, PROJECTION_PASSES_SMOOTH, p)
                        pb = pbn
                        vb = vbn
                        work = work + wk
                        break
                    # crossing times from the quintic through both ends
                    k5a, k5b, k5p, lam5 = solve(xn, vn, lock, 0, nothing, ld, no_force, p)
                    taus = vec()
                    vels = vec()
                    first_tau = rem
                    for k in range(n):
                        if mode[k] == 0 and (xn[k] >= p.latch_at or xn[k] < p.phi_min):
                            target = p.phi_min
                            if xn[k] >= p.latch_at:
                                target = p.latch_at
                            tau, vel = crossing(x[k], v[k], k1a[k], xn[k], vn[k], k5a[k], rem, target)
                            taus[k] = tau
                            vels[k] = vel
                            if tau < first_tau:
                                first_tau = tau
                    hit = ivec()  # 1: latches now, 2: stops now
                    ke_event = zero  # the ring's kinetic energy there, for latch records
                    accs = vec()  # a hit's acceleration at the event, where known
                    if seg == 0:
                        xs, vs, pbs, vbs, wks, k1s = rk4(x, v, pb, vb, lock, first_tau, ld, p)
                        acc_s = vec()  # the accelerations there, for latch records only
                        n_latching = int(0)
                        for k in range(n):
                            if mode[k] == 0 and xn[k] >= p.latch_at:
                                n_latching = n_latching + 1
                        rate_scale = one
                        if n_latching > 0:
                            acc_s, ab_s, pw_s, lam_s = solve(xs, vs, lock, 0, nothing, ld, no_force, p)
                            net = work[0] + wks[0] - work[1] - wks[1] - impact
                            rate_scale, ke_event = energy_scale(xs, vs, vbs, x_start, v_start, vb_start, net, p)
                        for k in range(n):
                            if mode[k] == 0 and (xn[k] >= p.latch_at or xn[k] < p.phi_min):
                                target = p.phi_min
                                kind_k = int(2)
                                if xn[k] >= p.latch_at:
                                    target = p.latch_at
                                    kind_k = int(1)
                                # one Newton step from the re-integrated state for the time; its
                                # rate is that state's (the accelerations right at straight are
                                # ill-conditioned, and the step is tiny)
                                dtau = zero
                                if vs[k] != zero:
                                    dtau = (target - xs[k]) / vs[k]
                                if dtau <= p.event_window or taus[k] <= first_tau:
                                    hit[k] = kind_k
                                    taus[k] = first_tau + dtau
                                    vels[k] = vs[k] * rate_scale
                                    accs[k] = acc_s[k]
                        x = xs
                        v = vs
                        pb = pbs
                        vb = vbs
                        work = work + wks
                    else:
                        net = work[0] + wk[0] - work[1] - wk[1] - impact
                        rate_scale, ke_event = energy_scale(xn, vn, vbn, x_start, v_start, vb_start, net, p)
                        for k in range(n):
                            if mode[k] == 0 and (xn[k] >= p.latch_at or xn[k] < p.phi_min):
                                hit[k] = 2
                                if xn[k] >= p.latch_at:
                                    hit[k] = 1
                                    vels[k] = vels[k] * rate_scale
                        x = xn
                        v = vn
                        pb = pbn
                        vb = vbn
                        work = work + wk
                    # apply the events; the kinetic energy they take (the plastic impact, then
                    # the snap onto the stop or straight) is booked as impact loss
                    pmq, momq, ke_before = momenta(x, v, vb, p)
                    old = mode
                    first_k = int(-1)
                    for k in range(n):
                        if hit[k] == 1:
                            mode[k] = 1
                            room = t_step_end - (t_sub + t_in)
                            tau_k, vel_k = latch_record(taus[k], vels[k], accs[k], room, ke_event, p)
                            taus[k] = tau_k
                            vels[k] = vel_k
                            t_latch_s[i, k] = t_sub + t_in + taus[k]
                            phidot_latch_rad_s[i, k] = vels[k]
                            latch_group[i, k] = k
                            if first_k < 0:
                                first_k = k
                            elif taus[k] < taus[first_k]:
                                first_k = k
                        elif hit[k] == 2:
                            mode[k] = 2
                    if first_k >= 0:
                        kind0, ai, aj = half_plane(old)
                        kind, bi, bj = half_plane(mode)
                        if kind != 0:
                            for k in range(n):
                                if mode[k] != 1 and (kind == 1 or (k != bi and k != bj)):
                                    mode[k] = 1
                        if kind != 0 or kind0 != 0:
                            # one latch for the group (an antipodal pair that crossed together is
                            # one too): the first hinge's time and rate
                            for k in range(n):
                                if old[k] != 1 and mode[k] == 1:
                                    t_latch_s[i, k] = t_sub + t_in + taus[first_k]
                                    phidot_latch_rad_s[i, k] = vels[first_k]
                                    latch_group[i, k] = first_k
                    # The impact where the hinges are: velocities on the closure as they came (old
                    # locks, so that the impact does not depend on where the chain is cut), then
                    # the generalized momenta of the free coordinates kept under the new locks.
                    lock_before = lock
                    lock = locks_of(mode)
                    x, v = project(x, v, lock_before, lock_before, 1, p)
                    pm, mom, ke_unused = momenta(x, v, vb, p)
                    v, vb, pw, lam = solve(x, v, lock, 1, pm, ld, mom, p)
                    # then, at rest, onto straight or the stop, the free angles closing the ring
                    for k in range(n):
                        if old[k] != mode[k]:
                            if mode[k] == 1:
                                x[k] = p.phi_latch
                            else:
                                x[k] = p.phi_min
                    x, v = project(x, v, lock, lock, PROJECTION_PASSES_EVENT, p)
                    pm2, mom2, ke_after = momenta(x, v, vb, p)
                    impact = impact + ke_before - ke_after
                    t_in = t_in + first_tau
                    rem = rem - first_tau
                done = done + h_piece
        for k in range(n):
            phi_rad[i, k] = x[k]
            phidot_rad_s[i, k] = v[k]
            hinge_mode[i, k] = mode[k]
        base_pos_m[i] = pb
        base_vel_m_s[i] = vb
        hinge_work_j[i] = hinge_work_j[i] + work[0]
        friction_loss_j[i] = friction_loss_j[i] + work[1]
        motor_work_j[i] = motor_work_j[i] + work[2]
        impact_loss_j[i] = impact_loss_j[i] + impact

    @wp.kernel(module="unique", module_options=_KERNEL_OPTIONS)
    def reset_kernel(
        p: Params,
        mask: wp.array(dtype=wp.int32),
        phi0_rad: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
        tension_n: wp.array2d(dtype=dtype),
        base_pos_m: wp.array(dtype=vec2),
        base_vel_m_s: wp.array(dtype=vec2),
        motor_work_j: wp.array(dtype=dtype),
        hinge_work_j: wp.array(dtype=dtype),
        friction_loss_j: wp.array(dtype=dtype),
        impact_loss_j: wp.array(dtype=dtype),
        step_count: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        if mask[i] == 0:
            return
        per_section = phi0_rad.shape[1] > 1
        x = vec()
        v = vec()
        free = ivec()
        w_sum = zero
        for k in range(n):
            j = int(0)
            if per_section:
                j = k
            x[k] = wp.clamp(phi0_rad[i, j], p.phi_min, p.phi_latch)
            w_sum = w_sum + dtype(2.0) * p.a * wp.sin(half * x[k])
        # unequal initial angles: the nearest closed ring
        x, v = project(x, v, free, free, 8, p)
        for k in range(n):
            phi_rad[i, k] = x[k]
            phidot_rad_s[i, k] = zero
            hinge_mode[i, k] = 0
            t_latch_s[i, k] = dtype(-1.0)
            phidot_latch_rad_s[i, k] = zero
            latch_group[i, k] = -1
            tension_n[i, k] = zero
        w_mean = w_sum / dtype(n)
        tan_half = wp.sin(dtype(math.pi) / dtype(n)) / wp.cos(dtype(math.pi) / dtype(n))
        base_pos_m[i] = vec2(-half * w_mean, -half * w_mean / tan_half)
        base_vel_m_s[i] = vec2(zero, zero)
        motor_work_j[i] = zero
        hinge_work_j[i] = zero
        friction_loss_j[i] = zero
        impact_loss_j[i] = zero
        step_count[i] = 0

    vec12 = wp.types.vector(length=12, dtype=dtype)

    @wp.func
    def vector_of_diagnostics(ke: dtype, mom: vec2, gap: vec2, ab: vec2, lam: vec2, pw: vec3) -> vec12:
        return vec12(ke, mom[0], mom[1], gap[0], gap[1], ab[0], ab[1], lam[0], lam[1], pw[0], pw[1], pw[2])

    @wp.kernel(module="unique", module_options=_KERNEL_OPTIONS)
    def diagnostics_kernel(
        p: Params,
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        command: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        base_vel_m_s: wp.array(dtype=vec2),
        phiddot_out: wp.array2d(dtype=dtype),
        scalars_out: wp.array2d(dtype=dtype),
    ):
        i = wp.tid()
        ld = loads_of(i, command, friction_nms, cable_terms, p)
        x = vec()
        v = vec()
        mode = ivec()
        for k in range(n):
            x[k] = phi_rad[i, k]
            v[k] = phidot_rad_s[i, k]
            mode[k] = hinge_mode[i, k]
        acc, ab, pw, lam = solve(x, v, locks_of(mode), 0, vec(), ld, vec2(zero, zero), p)
        pm, mom, ke = momenta(x, v, base_vel_m_s[i], p)
        gap = closure_gap(x, p)
        for k in range(n):
            phiddot_out[i, k] = acc[k]
        vals = vector_of_diagnostics(ke, mom, gap, ab, lam, pw)
        for j in range(12):
            scalars_out[i, j] = vals[j]

    return Params, step_kernel, reset_kernel, diagnostics_kernel, vec, ivec, vec2


DIAGNOSTIC_NAMES = (
    "kinetic_energy_j",
    "momentum_x_kg_m_s",
    "momentum_y_kg_m_s",
    "closure_x_m",
    "closure_y_m",
    "base_acc_x_m_s2",
    "base_acc_y_m_s2",
    "closure_force_x_n",
    "closure_force_y_n",
    "hinge_power_w",
    "friction_power_w",
    "motor_power_w",
)


# --- data --------------------------------------------------------------------------------
@dataclass
class RingModel:
    """Constants of the ring and the per-ring, per-hinge data (top, diagonal, bottom): friction
    [N m s] and cable arms [m] (the cable's real mu_p may differ per ring and from the design)."""

    geometry: SectionGeometry
    params: RingParams
    friction_nms: wp.array  # (num_rings, N, 3)
    dtype: type
    device: str
    kernel_params: object
    cable_terms: wp.array = None  # (num_rings, N, 3), see _cable_terms
    capstan_mu: np.ndarray = None  # (num_rings,): each ring's real mu_p

    @property
    def num_rings(self) -> int:
        return self.friction_nms.shape[0]

    @property
    def num_sections(self) -> int:
        return self.params.sections


@dataclass
class RingState:
    """Per-ring state; per-section arrays are (num_rings, N).

    hinge_mode: 0 free, 1 latched, 2 at the fold stop. t_latch_s is -1 until the hinge latches;
    latch_group is the section whose latch brought this one (itself if alone, -1 if unlatched).
    tension_n: cable tension arriving at the section (its top pulley) during the last step.
    base_*: vertical 0's in-plane position and velocity. The work and loss accumulators count
    from the last reset: motor, hinge torques, viscous friction, plastic impacts.
    """

    phi_rad: wp.array
    phidot_rad_s: wp.array
    hinge_mode: wp.array
    t_latch_s: wp.array
    phidot_latch_rad_s: wp.array
    latch_group: wp.array
    tension_n: wp.array
    base_pos_m: wp.array
    base_vel_m_s: wp.array
    motor_work_j: wp.array
    hinge_work_j: wp.array
    friction_loss_j: wp.array
    impact_loss_j: wp.array
    step_count: wp.array

    def arrays(self):
        return [
            self.phi_rad,
            self.phidot_rad_s,
            self.hinge_mode,
            self.t_latch_s,
            self.phidot_latch_rad_s,
            self.latch_group,
            self.tension_n,
            self.base_pos_m,
            self.base_vel_m_s,
            self.motor_work_j,
            self.hinge_work_j,
            self.friction_loss_j,
            self.impact_loss_j,
            self.step_count,
        ]


@dataclass
class RingControl:
    """Motor command a per ring and motor, shape (num_rings, motors): tension = clip(a, 0, 1) T_max."""

    command: wp.array


def _friction_array(friction_nms, num_rings: int, n: int) -> np.ndarray:
    f = np.asarray(friction_nms, dtype=np.float64)
    if f.ndim == 1:  # one value per ring
        f = f[:, None, None]
    elif f.ndim == 2:  # one value per section, for all three hinges
        f = f[:, :, None]
    try:
        f = np.broadcast_to(f, (num_rings, n, 3))
    except ValueError:
        raise ValueError(
            f"friction_nms of shape {np.shape(friction_nms)} does not fit "
            f"(rings, sections, hinges) = ({num_rings}, {n}, 3)"
        ) from None
    bad = ~np.isfinite(f) | (f < 0.0)
    if bad.any():
        raise ValueError(f"friction_nms must be finite and >= 0, got {f[bad][0]}")
    return f


def _capstan_mu_array(capstan_mu, num_rings: int) -> np.ndarray:
    mu = np.asarray(capstan_mu, dtype=np.float64)
    if mu.ndim > 1 or (mu.ndim == 1 and mu.shape != (num_rings,)):
        raise ValueError(f"capstan_mu must be a scalar or one value per ring ({num_rings},), got shape {mu.shape}")
    bad = ~np.isfinite(mu) | (mu < 0.0)
    if bad.any():
        raise ValueError(f"capstan_mu must be finite and >= 0, got {float(mu[bad].flat[0])!r}")
    return np.broadcast_to(mu, (num_rings,)).copy()


def _cable_terms(radii: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """What the step reads of each ring's cable, per section (R, N, 3): the hinge torque per unit
    motor tension at the top and bottom hinges together and at the diagonal one [m], and the
    tension factor at the top pulley (for tension_n)."""
    r_top, r_d, r_bot = radii[:, 0], radii[:, 1], radii[:, 2]
    f_top, f_d, f_bot = factor[..., 0], factor[..., 1], factor[..., 2]
    # one product where the two radii agree: a uniform cable rounds as it always did
    hb = np.where(r_top == r_bot, r_top * (f_top + f_bot), r_top * f_top + r_bot * f_bot)
    return np.stack([hb, r_d * f_d, f_top], axis=-1)


def cable_terms(params: RingParams, capstan_mu) -> np.ndarray:
    """(R, N, 3) the cable terms a RingModel holds (see _cable_terms) for rings of the design
    `params` whose real cables have mu_p = capstan_mu (R,): what an env writes into
    `model.cable_terms` when it draws a new cable for a ring."""
    mu = _capstan_mu_array(capstan_mu, int(np.size(capstan_mu)))
    return _cable_terms(pulley_radii(params), cable_layout(params, mu)[1])


def make_ring_model(
    geometry: SectionGeometry,
    params: RingParams,
    num_rings: int,
    friction_nms=None,
    dtype=wp.float32,
    device: str = "cpu",
    capstan_mu=None,
) -> RingModel:
    """A model of `num_rings` rings.

    friction_nms [N m s]: a scalar (default: the ring file's), one per ring (R,), one per section
    (R, N) or one per hinge (R, N, 3) in cable order top, diagonal, bottom (friction_scatter_nms
    draws it). capstan_mu: the real cable's mu_p, a scalar (default: the ring file's) or one per
    ring (R,); the pulley radii (params.grading) stay those of the design.
    """
    if int(num_rings) < 1:
        raise ValueError(f"num_rings must be >= 1, got {num_rings}")
    if dtype not in (wp.float32, wp.float64):
        raise ValueError(f"dtype must be wp.float32 or wp.float64, got {dtype!r}")
    n = params.sections
    friction = _friction_array(params.friction_nms if friction_nms is None else friction_nms, num_rings, n)
    Params = _build(dtype, n)[0]
    vec = _build(dtype, n)[4]
    mu = _capstan_mu_array(params.capstan_mu if capstan_mu is None else capstan_mu, int(num_rings))
    radii = pulley_radii(params)
    terms = _cable_terms(radii, cable_layout(params, mu)[1])
    e = section_directions(n)
    g = geometry
    p = Params()
    p.a = g.horizontal_half_m
    p.h = g.height_m
    p.k_diag = g.diagonal_half_m**2 - g.height_m**2 / 4.0 - g.horizontal_half_m**2
    p.m_h = g.horizontal_half_mass_kg
    p.m_d = g.diagonal_half_mass_kg
    p.m_body = g.vertical_mass_kg + 4.0 * g.horizontal_half_mass_kg + 2.0 * g.diagonal_half_mass_kg
    p.phi_latch = g.phi_latch_rad
    p.phi_min = params.phi_min_rad
    p.dt_sub = g.control_dt_s / params.substeps
    p.control_dt = g.control_dt_s
    p.substeps = params.substeps
    p.clamped = int(params.clamped)
    p.latch_at = g.phi_latch_rad - LATCH_ZONE_RAD[dtype]
    cut_w, floor_w, cut_g, floor_g = CLOSURE_CUT[dtype]
    p.cut_w = cut_w
    p.floor_w = floor_w * g.horizontal_half_m**2 / p.m_body
    p.cut_g = cut_g
    p.floor_g = floor_g * g.horizontal_half_m**2
    p.event_window = _EVENT_WINDOW[dtype] * p.dt_sub
    p.refine_zone = REFINE_ZONE_RAD
    p.refine_step = REFINE_STEP_RAD
    p.piece_turn = PIECE_TURN_RAD
    p.energy_tol = ENERGY_TOL[dtype]
    p.tension_max = params.tension_max_n
    p.per_motor = params.sections_per_motor
    p.ex = vec(*e[:, 0])
    p.ey = vec(*e[:, 1])
    p.r_hb = vec(*(radii[:, 0] + radii[:, 2]))
    p.r_d = vec(*radii[:, 1])
    np_dtype = wp.dtype_to_numpy(dtype)
    as_array = lambda a: wp.array(np.ascontiguousarray(a, dtype=np_dtype), dtype=dtype, device=device)  # noqa: E731
    return RingModel(geometry, params, as_array(friction), dtype, device, p, as_array(terms), mu)


def check_phi0(params: RingParams, geometry: SectionGeometry, phi0_rad) -> None:
    phi0 = np.asarray(phi0_rad, dtype=np.float64)
    bad = ~np.isfinite(phi0) | (phi0 < params.phi_min_rad) | (phi0 >= geometry.phi_latch_rad)
    if bad.any():
        raise ValueError(
            f"phi0 must lie in [phi_min, phi_latch) = [{math.degrees(params.phi_min_rad):g}, "
            f"{math.degrees(geometry.phi_latch_rad):g}) deg, got "
            f"{math.degrees(phi0[bad].flat[0]):g} deg"
        )


def _phi0_array(model: RingModel, phi0_rad) -> wp.array:
    """phi0 as a (R, 1) or (R, N) device array; the reset closes unequal angles."""
    r, n = model.num_rings, model.num_sections
    phi0 = np.asarray(model.geometry.phi0_rad if phi0_rad is None else phi0_rad, dtype=np.float64)
    check_phi0(model.params, model.geometry, phi0)
    if phi0.ndim == 0 or phi0.shape == (r,):
        phi0 = np.broadcast_to(phi0.reshape(-1, 1), (r, 1))
    elif phi0.shape != (r, n):
        raise ValueError(f"phi0_rad must be a scalar, ({r},) or ({r}, {n}), got shape {phi0.shape}")
    return wp.array(
        np.ascontiguousarray(phi0, dtype=wp.dtype_to_numpy(model.dtype)), dtype=model.dtype, device=model.device
    )


def make_ring_state(model: RingModel, phi0_rad=None) -> RingState:
    """Rings at rest at phi0 (scalar, per ring (R,), or per section (R, N); default the section
    file's phi0), closed, vertical 0 where the regular ring centred on the axis has it."""
    r, n, dtype, device = model.num_rings, model.num_sections, model.dtype, model.device
    vec2 = _build(dtype, n)[6]
    z2 = lambda dt: wp.zeros((r, n), dtype=dt, device=device)  # noqa: E731
    z1 = lambda dt: wp.zeros(r, dtype=dt, device=device)  # noqa: E731
    state = RingState(
        z2(dtype),
        z2(dtype),
        z2(wp.int32),
        z2(dtype),
        z2(dtype),
        z2(wp.int32),
        z2(dtype),
        z1(vec2),
        z1(vec2),
        z1(dtype),
        z1(dtype),
        z1(dtype),
        z1(dtype),
        z1(wp.int32),
    )
    mask = wp.ones(r, dtype=wp.int32, device=device)
    ring_reset(model, state, mask, _phi0_array(model, phi0_rad))
    return state


def make_ring_control(model: RingModel) -> RingControl:
    return RingControl(wp.zeros((model.num_rings, model.params.num_motors), dtype=model.dtype, device=model.device))


def ring_step(model: RingModel, state: RingState, control: RingControl) -> None:
    """Advance every ring by one control period, in place (no allocation, no host sync)."""
    kernel = _build(model.dtype, model.num_sections)[1]
    wp.launch(
        kernel,
        dim=model.num_rings,
        inputs=[model.kernel_params, model.friction_nms, model.cable_terms, control.command, *state.arrays()],
        device=model.device,
        block_dim=CUDA_BLOCK_DIM,
    )


def ring_reset(model: RingModel, state: RingState, mask: wp.array, phi0_rad: wp.array) -> None:
    """Put the rings where `mask` (int32, (R,)) is nonzero back at rest.

    phi0_rad: device array (R, 1) (one angle per ring) or (R, N) (per section; the reset then
    moves the angles to the nearest closed ring). Values are clamped into [phi_min, phi_latch].
    """
    kernel = _build(model.dtype, model.num_sections)[2]
    if phi0_rad.ndim == 1:
        phi0_rad = phi0_rad.reshape((phi0_rad.shape[0], 1))
    wp.launch(
        kernel, dim=model.num_rings, inputs=[model.kernel_params, mask, phi0_rad, *state.arrays()], device=model.device
    )


def ring_diagnostics(model: RingModel, state: RingState, control: RingControl) -> dict:
    """Per ring, at the current state (numpy, for checks and plots): the DIAGNOSTIC_NAMES
    scalars (kinetic energy, linear momentum, closure gap, base acceleration, the closure force
    Lambda, the powers) and phiddot_rad_s2 (R, N)."""
    kernel = _build(model.dtype, model.num_sections)[3]
    r, n = model.num_rings, model.num_sections
    acc = wp.zeros((r, n), dtype=model.dtype, device=model.device)
    out = wp.zeros((r, len(DIAGNOSTIC_NAMES)), dtype=model.dtype, device=model.device)
    wp.launch(
        kernel,
        dim=r,
        inputs=[
            model.kernel_params,
            model.friction_nms,
            model.cable_terms,
            control.command,
            state.phi_rad,
            state.phidot_rad_s,
            state.hinge_mode,
            state.base_vel_m_s,
            acc,
            out,
        ],
        device=model.device,
    )
    vals = out.numpy().astype(np.float64)
    result = {name: vals[:, j] for j, name in enumerate(DIAGNOSTIC_NAMES)}
    result["phiddot_rad_s2"] = acc.numpy().astype(np.float64)
    return result


# --- open-loop rollout -------------------------------------------------------------------
def tension_per_step(times_s, tension_n, control_dt_s: float, tension_max_n: float, num_motors: int = 1) -> np.ndarray:
    """The motor tension in force at the start of every control step, shape (steps, motors).

    Rows (t_s, tension_n) hold from each row's time to the next; the first row is at t = 0 and
    the last row's time ends the schedule. tension_n is (rows,) (every motor alike) or
    (rows, motors), each in [0, T_max].
    """
    t = np.asarray(times_s, dtype=np.float64)
    tens = np.asarray(tension_n, dtype=np.float64)
    if tens.ndim == 1:
        tens = np.repeat(tens[:, None], num_motors, axis=1)
    if t.ndim != 1 or t.size < 2 or tens.shape != (t.size, num_motors):
        raise ValueError(
            f"the schedule needs >= 2 rows of t_s and {num_motors} tension(s), got "
            f"t_s {t.shape} and tension_n {np.shape(tension_n)}"
        )
    if not np.all(np.isfinite(t)) or t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"t_s must start at 0 and increase, got {t.tolist()[:6]}")
    bad = ~np.isfinite(tens) | (tens < 0.0) | (tens > tension_max_n)
    if bad.any():
        raise ValueError(
            f"tension_n must lie in [0, {tension_max_n:g}] N (a cable can only pull, "
            f"up to T_max), got {float(tens[bad][0])!r}"
        )
    n_steps = int(math.floor(t[-1] / control_dt_s + 1e-9))
    starts = np.arange(n_steps) * control_dt_s
    return tens[np.searchsorted(t, starts + 1e-12, side="right") - 1]


def ring_rollout(
    geometry: SectionGeometry,
    params: RingParams,
    times_s,
    tension_n,
    friction_nms=None,
    phi0_rad=None,
    device: str = "cpu",
    dtype=wp.float64,
    on_state=None,
) -> dict:
    """One ring, open loop, under a motor-tension schedule (see tension_per_step).

    Returns, one row per control step boundary from t = 0 (steps + 1 rows): t_s, phi_rad,
    phidot_rad_s, hinge_mode (rows, N), tension_n (rows, N: the cable tension at each section in
    force from that row's time; the last row repeats the one before); per section t_latch_s,
    phidot_latch_rad_s (NaN if unlatched) and latch_group (-1); the works at the end [J].
    `on_state(step, state, control)`, if given, is called at t = 0 and after every step (logging).
    """
    per_step = tension_per_step(times_s, tension_n, geometry.control_dt_s, params.tension_max_n, params.num_motors)
    model = make_ring_model(geometry, params, 1, friction_nms, dtype=dtype, device=device)
    if phi0_rad is not None and np.ndim(phi0_rad) > 0:  # one angle per section
        phi0_rad = np.asarray(phi0_rad, dtype=np.float64).reshape(1, -1)
    state = make_ring_state(model, phi0_rad)
    control = make_ring_control(model)
    steps = per_step.shape[0]
    n = params.sections
    rows = {name: np.empty((steps + 1, n)) for name in ("phi_rad", "phidot_rad_s", "tension_n")}
    rows["hinge_mode"] = np.zeros((steps + 1, n), dtype=np.int32)
    rows["phi_rad"][0] = state.phi_rad.numpy()[0]
    rows["phidot_rad_s"][0] = 0.0
    np_dtype = wp.dtype_to_numpy(dtype)
    if on_state is not None:
        on_state(0, state, control)
    for s in range(steps):
        control.command.assign((per_step[s] / params.tension_max_n).astype(np_dtype).reshape(1, -1))
        ring_step(model, state, control)
        rows["tension_n"][s] = state.tension_n.numpy()[0]
        rows["phi_rad"][s + 1] = state.phi_rad.numpy()[0]
        rows["phidot_rad_s"][s + 1] = state.phidot_rad_s.numpy()[0]
        rows["hinge_mode"][s + 1] = state.hinge_mode.numpy()[0]
        if on_state is not None:
            on_state(s + 1, state, control)
    rows["tension_n"][steps] = rows["tension_n"][steps - 1] if steps else 0.0
    latched = state.hinge_mode.numpy()[0] == MODE_LATCHED
    t_latch = np.where(latched, state.t_latch_s.numpy()[0], np.nan)
    v_latch = np.where(latched, state.phidot_latch_rad_s.numpy()[0], np.nan)
    return {
        "t_s": np.arange(steps + 1) * geometry.control_dt_s,
        **rows,
        "t_latch_s": t_latch,
        "phidot_latch_rad_s": v_latch,
        "latch_group": state.latch_group.numpy()[0].copy(),
        "motor_work_j": float(state.motor_work_j.numpy()[0]),
        "hinge_work_j": float(state.hinge_work_j.numpy()[0]),
        "friction_loss_j": float(state.friction_loss_j.numpy()[0]),
        "impact_loss_j": float(state.impact_loss_j.numpy()[0]),
    }


friction_array = _friction_array
