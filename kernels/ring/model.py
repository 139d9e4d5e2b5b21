"""The ring's data and their launches, in Newton's manner (docs/model.md sections 2.6, 2.7, 2.18, 2.19).

A `RingModel` (constants, per-ring friction and cable terms), a `RingState` (per-ring and
per-section arrays), a `RingControl` (the motor tensions [N]); `ring_step` advances every ring by
one control period (no allocation, no host sync: capturable in a CUDA graph), `ring_reset` puts
masked rings back at rest, `ring_diagnostics` reads energies and forces for checks and plots.
"""

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from kernels.bounds import check_friction, check_hinge_torque
from kernels.geometry import SectionGeometry
from kernels.ring.funcs import make_funcs
from kernels.ring.kernels import DIAGNOSTIC_NAMES, make_kernels
from kernels.ring.lanes import block_dim_of
from kernels.ring.layout import cable_layout, cable_terms_of, capstan_mu_array, pulley_radii, section_directions
from kernels.ring.params import (
    CLOSURE_CUT,
    CUDA_BLOCK_DIM,
    ENERGY_TOL,
    EVENT_WINDOW,
    LATCH_ZONE_RAD,
    PIECE_TURN_RAD,
    REFINE_STEP_RAD,
    REFINE_ZONE_RAD,
    RingParams,
)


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
    cable_terms: wp.array = None  # (num_rings, N, 3), see layout.cable_terms_of
    capstan_mu: np.ndarray = None  # (num_rings,): each ring's real mu_p
    # (num_rings, 4) per ring: the horizontal and diagonal half rod masses, the body mass (one
    # vertical and a section's six half rods) [kg] and the closure solve's floor they set (rod_mass_table)
    rod_masses: wp.array = None
    step_kernel: str = "serial"  # STEP_KERNELS: "serial", a thread per ring; "lanes", a block per ring

    @property
    def num_rings(self) -> int:
        return self.friction_nms.shape[0]

    @property
    def num_sections(self) -> int:
        return self.params.sections


@dataclass
class RingState:
    """Per-ring state; per-section arrays are (num_rings, N).

    hinge_mode: MODE_FREE (0) free, MODE_LATCHED (1) latched, MODE_STOPPED (2) at the fold stop.
    t_latch_s is -1 until the hinge latches; latch_group is the section whose latch brought this
    one (itself if alone, -1 if unlatched).
    tension_n: cable tension arriving at the section (its top pulley) during the last step.
    base_*: vertical 0's in-plane position and velocity. The work and loss accumulators count
    from the last reset: motor, hinge torques, viscous friction, plastic impacts.
    motor_tension_n: what each motor applied over the last step [N], (num_rings, motors): its
    command within [0, T_max], slew-limited where the design limits it (RingParams.tension_slew_n_per_s).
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
    motor_tension_n: wp.array = None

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
    """The tension of every motor [N], per ring and motor, shape (num_rings, motors), held over the
    control step; the kernel takes it within [0, T_max] (a cable can only pull). An env's or a
    controller's normalized command a becomes T = clip(a, 0, 1) T_max by `tension_from_command`."""

    tension_n: wp.array


def tension_from_command(command, tension_max_n: float, dtype=wp.float64) -> np.ndarray:
    """The motor tensions T = clip(a, 0, 1) T_max [N] of normalized commands a (numpy, any shape),
    rounded as the ring's control in `dtype` holds them: a in dtype, clipped, times T_max in dtype
    (an env on torch does the same operations)."""
    np_dtype = wp.dtype_to_numpy(dtype)
    a = np.asarray(command, dtype=np.float64).astype(np_dtype)
    return np.clip(a, np_dtype(0.0), np_dtype(1.0)) * np_dtype(tension_max_n)


def friction_array(friction_nms, num_rings: int, n: int) -> np.ndarray:
    """Per-hinge friction [N m s] (num_rings, N, 3) from a scalar, one value per ring (R,), per
    section (R, N) or per hinge (R, N, 3) (checked: finite and >= 0)."""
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


def make_ring_model(
    geometry: SectionGeometry,
    params: RingParams,
    num_rings: int,
    friction_nms=None,
    dtype=wp.float32,
    device: str = "cpu",
    capstan_mu=None,
    rod_mass_factors=None,
) -> RingModel:
    """A model of `num_rings` rings.

    friction_nms [N m s]: a scalar (default: the ring file's), one per ring (R,), one per section
    (R, N) or one per hinge (R, N, 3) in cable order top, diagonal, bottom (friction_scatter_nms
    draws it). capstan_mu: the real cable's mu_p, a scalar (default: the ring file's) or one per
    ring (R,); the pulley radii (params.grading) stay those of the design. rod_mass_factors: each
    ring's rod masses over the geometry's, (R, 3) for the horizontal, diagonal and vertical rods
    (ROD_MASS_KINDS; default 1: every ring the geometry's).
    """
    if int(num_rings) < 1:
        raise ValueError(f"num_rings must be >= 1, got {num_rings}")
    if dtype not in (wp.float32, wp.float64):
        raise ValueError(f"dtype must be wp.float32 or wp.float64, got {dtype!r}")
    check_design(params, geometry, "the ring's design")  # the commands check it first, naming its file
    n = params.sections
    friction = friction_array(params.friction_nms if friction_nms is None else friction_nms, num_rings, n)
    funcs = make_funcs(dtype, n)
    mu = capstan_mu_array(params.capstan_mu if capstan_mu is None else capstan_mu, int(num_rings))
    radii = pulley_radii(params)
    terms = cable_terms_of(radii, cable_layout(params, mu)[1])
    e = section_directions(n)
    g = geometry
    p = funcs.Params()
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
    p.event_window = EVENT_WINDOW[dtype] * p.dt_sub
    p.refine_zone = REFINE_ZONE_RAD
    p.refine_step = REFINE_STEP_RAD
    p.piece_turn = PIECE_TURN_RAD
    p.energy_tol = ENERGY_TOL[dtype]
    p.tension_max = params.tension_max_n
    p.per_motor = params.sections_per_motor
    p.ex = funcs.vec(*e[:, 0])
    p.ey = funcs.vec(*e[:, 1])
    p.r_hb = funcs.vec(*(radii[:, 0] + radii[:, 2]))
    p.r_d = funcs.vec(*radii[:, 1])
    p.damper = params.hinge_damper_nms
    factors = np.ones((int(num_rings), len(ROD_MASS_KINDS))) if rod_mass_factors is None else rod_mass_factors
    np_dtype = wp.dtype_to_numpy(dtype)
    as_array = lambda a: wp.array(np.ascontiguousarray(a, dtype=np_dtype), dtype=dtype, device=device)  # noqa: E731
    model = RingModel(geometry, params, as_array(friction), dtype, device, p, as_array(terms), mu)
    model.rod_masses = as_array(rod_mass_table(geometry, factors, dtype))
    return model


def check_phi0(params: RingParams, geometry: SectionGeometry, phi0_rad, name: str = "phi0") -> None:
    """ValueError naming `name` (the flag or key phi0 came from) unless every phi0 lies in
    [phi_min, phi_latch)."""
    phi0 = np.asarray(phi0_rad, dtype=np.float64)
    bad = ~np.isfinite(phi0) | (phi0 < params.phi_min_rad) | (phi0 >= geometry.phi_latch_rad)
    if bad.any():
        raise ValueError(
            f"{name} must lie in [phi_min, phi_latch) = [{math.degrees(params.phi_min_rad):g}, "
            f"{math.degrees(geometry.phi_latch_rad):g}) deg, got "
            f"{math.degrees(phi0[bad].flat[0]):g} deg"
        )


def check_braking(params: RingParams, geometry: SectionGeometry, friction_nms, name: str) -> None:
    """ValueError naming the value where a hinge friction (`name`: what it is and where it came
    from) plus the design's damper brakes a hinge more than the integrator holds with the ring's
    substeps (kernels.bounds.check_friction): the kernel brakes each hinge by both (loads_of)."""
    braking = np.asarray(friction_nms, dtype=np.float64) + params.hinge_damper_nms
    check_friction(braking, geometry, f"{name}, plus the design's hinge damper", substeps=params.substeps)


def check_design(params: RingParams, geometry: SectionGeometry, source: str) -> None:
    """ValueError naming `source` (the file or flag the design came from) where the ring and the
    section cannot run together: its fold stop at or above the section's phi0 (the ring starts
    folded at phi0), a hinge torque above the integrator's bound (the largest pulley at T_max,
    kernels.bounds.check_hinge_torque), or its own friction with the damper above the friction
    bound. Every design a command builds (ring.toml, --sections, a ring-control file's [design],
    a policy.json's ring_params) passes here before any work."""
    if not params.phi_min_rad < geometry.phi0_rad:
        raise ValueError(
            f"{source}: hinges.phi_min_deg = {math.degrees(params.phi_min_rad):g} deg must be below the section's "
            f"phi0 = {math.degrees(geometry.phi0_rad):g} deg (section.toml motion.phi0_deg): the ring starts "
            f"folded at phi0, and its fold stop cannot lie above"
        )
    check_hinge_torque(float(np.max(pulley_radii(params))), params.tension_max_n, geometry, f"{source}: cable")
    check_braking(params, geometry, params.friction_nms, f"{source}: hinges.friction_nms")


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
    vec2 = make_funcs(dtype, n).vec2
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
        wp.zeros((r, model.params.num_motors), dtype=dtype, device=device),
    )
    mask = wp.ones(r, dtype=wp.int32, device=device)
    ring_reset(model, state, mask, _phi0_array(model, phi0_rad))
    return state


def make_ring_control(model: RingModel) -> RingControl:
    """Every motor at zero tension."""
    return RingControl(wp.zeros((model.num_rings, model.params.num_motors), dtype=model.dtype, device=model.device))


# The thread per ring is the kernel: the block per ring was 4.6 to 7 times slower on an H200 and
# matches it to the bit only on the CPU, not on the GPU (docs/benchmarks.md, "A block per ring").
STEP_KERNELS = ("serial", "lanes")


def uses_lanes(model: RingModel) -> bool:
    """Does ring_step run the block-per-ring kernel (kernels.step_lanes) for this model?"""
    if model.step_kernel not in STEP_KERNELS:
        raise ValueError(f"step_kernel must be one of {', '.join(STEP_KERNELS)}, got {model.step_kernel!r}")
    return model.step_kernel == "lanes"


ROD_MASS_KINDS = ("horizontal", "diagonal", "vertical")


def rod_mass_table(geometry: SectionGeometry, factors, dtype) -> np.ndarray:
    """RingModel.rod_masses for rings whose rods weigh `factors` (R, 3) times the geometry's
    (ROD_MASS_KINDS; checked finite and > 0): the half rod masses, the body mass and the closure
    solve's floor, in float64 as make_ring_model computes the shared ones (a factor of 1 gives
    them to the bit)."""
    f = np.asarray(factors, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != len(ROD_MASS_KINDS):
        raise ValueError(f"rod_mass_factors must be (rings, {len(ROD_MASS_KINDS)}), got shape {f.shape}")
    if not np.all(np.isfinite(f) & (f > 0.0)):
        raise ValueError(f"rod_mass_factors must be finite and > 0, got {f[~(np.isfinite(f) & (f > 0.0))][0]}")
    g = geometry
    m_h = g.horizontal_half_mass_kg * f[:, 0]
    m_d = g.diagonal_half_mass_kg * f[:, 1]
    m_body = g.vertical_mass_kg * f[:, 2] + 4.0 * m_h + 2.0 * m_d
    # the floor from the body mass as the kernel holds it (make_ring_model reads it back from Params)
    held = m_body.astype(wp.dtype_to_numpy(dtype)).astype(np.float64)
    floor_w = CLOSURE_CUT[dtype][1] * g.horizontal_half_m**2 / held
    return np.stack([m_h, m_d, m_body, floor_w], axis=1)


def ring_step(model: RingModel, state: RingState, control: RingControl) -> None:
    """Advance every ring by one control period, in place (no allocation, no host sync), with
    model.step_kernel: a thread per ring (kernels.step) or a block of threads per ring, a lane per
    section (kernels.step_lanes; on the CPU as cooperative fibers, for tests)."""
    kernels = make_kernels(model.dtype, model.num_sections)
    # what the motors apply: the commands within [0, T_max], slew-limited where the design says
    slew = model.params.tension_slew_n_per_s
    limited = slew is not None
    wp.launch(
        kernels.apply_tension,
        dim=(model.num_rings, model.params.num_motors),
        inputs=[
            control.tension_n,
            model.params.tension_max_n,
            slew * model.geometry.control_dt_s if limited else 0.0,
            int(limited),
            state.motor_tension_n,
        ],
        device=model.device,
    )
    inputs = [
        model.kernel_params,
        model.rod_masses,
        model.friction_nms,
        model.cable_terms,
        state.motor_tension_n,
        *state.arrays(),
    ]
    if uses_lanes(model):
        device = wp.get_device(model.device)
        if device.is_cpu:
            wp.config.enable_cpu_blocks = True  # the lanes as cooperative fibers (tests)
        wp.launch_tiled(
            kernels.step_lanes,
            dim=[model.num_rings],
            inputs=inputs,
            device=device,
            block_dim=block_dim_of(model.num_sections),
        )
        return
    wp.launch(kernels.step, dim=model.num_rings, inputs=inputs, device=model.device, block_dim=CUDA_BLOCK_DIM)


def ring_reset(model: RingModel, state: RingState, mask: wp.array, phi0_rad: wp.array) -> None:
    """Put the rings where `mask` (int32, (R,)) is nonzero back at rest.

    phi0_rad: device array (R, 1) (one angle per ring) or (R, N) (per section; the reset then
    moves the angles to the nearest closed ring). Values are clamped into [phi_min, phi_latch].
    """
    kernel = make_kernels(model.dtype, model.num_sections).reset
    if phi0_rad.ndim == 1:
        phi0_rad = phi0_rad.reshape((phi0_rad.shape[0], 1))
    wp.launch(
        kernel,
        dim=model.num_rings,
        inputs=[model.kernel_params, model.rod_masses, mask, phi0_rad, *state.arrays(), state.motor_tension_n],
        device=model.device,
    )


def ring_diagnostics(model: RingModel, state: RingState, control: RingControl) -> dict:
    """Per ring, at the current state (numpy, for checks and plots): the DIAGNOSTIC_NAMES
    scalars (kinetic energy, linear momentum, closure gap, base acceleration, the closure force
    Lambda, the powers) and phiddot_rad_s2 (R, N)."""
    kernel = make_kernels(model.dtype, model.num_sections).diagnostics
    r, n = model.num_rings, model.num_sections
    acc = wp.zeros((r, n), dtype=model.dtype, device=model.device)
    out = wp.zeros((r, len(DIAGNOSTIC_NAMES)), dtype=model.dtype, device=model.device)
    wp.launch(
        kernel,
        dim=r,
        inputs=[
            model.kernel_params,
            model.rod_masses,
            model.friction_nms,
            model.cable_terms,
            control.tension_n,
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
