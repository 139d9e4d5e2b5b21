"""One ring-truss section, batched over many environments (docs/model.md section 1).

The reduced model has one degree of freedom, the fold angle phi of the top and bottom V
(the diagonal V's angle psi follows from it). Lagrange's equation for it is

    M(phi) phiddot + 1/2 M'(phi) phidot^2 = u (2 + psi') - c (2 + psi'^2) phidot

with M(phi) the generalized inertia summed over the rods (uniform thin rods,
T = m/6 (|vP|^2 + vP.vQ + |vQ|^2)), u >= 0 the equal torque at the three V hinges and c the
viscous friction coefficient of each hinge. The hinges latch, perfectly plastic, when phi
reaches phi_d = pi.

The friction term is the sum of the three hinges' viscous torques weighted by their rates: the
top and bottom V hinges turn at phidot, the diagonal V hinge at psi' phidot, so with per-hinge
coefficients it is -(c_top + c_bottom + c_diag psi'^2) phidot. Only the sum c_top + c_bottom
enters (both hinges turn alike); `friction_nms` is their mean c and the diagonal hinge's
difference c_diag - c is a second per-env array (zero when the hinges are alike). The rod masses
enter only through m_0, m_1, m_2 of M(phi) (see `inertia_coefficients`), also per env.

In Newton's manner the data are plain: a `SectionModel` (constants, per-env friction and rod
masses), a `SectionState` (per-env phi, phidot, latch record), a `SectionControl` (per-env torque), and
`step()` advances a state by one control period with `substeps` RK4 steps (section.toml: 1; a
fast fold is split further). Every array is a Warp array: `wp.to_torch` views it with no copy.
Everything runs in float32 or float64; the kernels are built per scalar type (`make_kernels`).
`section_rollout` runs one section open loop under a torque per control step (truss-rollout).
"""

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import warp as wp

from kernels import quiet_warp
from kernels.bounds import (  # noqa: F401  (kernels.section's names of the bounds, as before)
    MAX_TORQUE_U_MAX,
    RK4_STABLE_FRACTION,
    check_friction,
    max_friction_nms,
    max_torque_nm,
)
from kernels.geometry import SectionGeometry, load_section

quiet_warp()

# Newton iterations that place the latch inside a substep; each halves the digits' error
# of the previous (quadratic convergence from a linear-interpolation start).
LATCH_NEWTON_ITERATIONS = 4

# Where the integrator holds (the friction and torque bounds): kernels/bounds.py.


# fast_math (CUDA only) turns sin, cos, sqrt and division into the hardware approximations;
# tests/physics/test_section_cuda.py checks the float32 trajectories against float64 on the CPU.
_KERNEL_OPTIONS = {"enable_backward": False, "fast_math": True}


# The most RK4 steps one substep is split into (a fast fold near straight).
MAX_SPLIT = 256


class SectionKernels(NamedTuple):
    """The Warp struct and kernels of the section in one scalar type (see step, reset, inertia_terms
    for their launches)."""

    Params: type  # the shared constants (SectionModel.params)
    step: object
    reset: object
    inertia: object
    # the functions a kernel of another module builds on (kernels/section_episode.py)
    env_params: object  # (Params, env, m_0, m_1, m_2, dc_diag) -> env's Params
    control_step: object  # (Params, torque, friction, phi, phidot, t0) -> one control period's end


@functools.cache
def make_kernels(dtype) -> SectionKernels:
    """The Warp struct, functions and kernels of the section for one scalar type (cached)."""

    @wp.struct
    class Params:
        a: dtype  # horizontal half length [m]
        h: dtype  # section height [m]
        # g^2 = b^2 - d^2/4 = k_diag + a^2 cos^2(phi/2): k_diag = b^2 - h^2/4 - a^2 is precomputed
        # in float64 so that the small g^2 near straight has no cancellation in float32.
        k_diag: dtype
        # M(phi) = m_0 + m_1 w'^2 + m_2 w^2 w'^2 / g^2 [kg m^2], from the half rod masses m_h
        # (horizontal), m_d (diagonal) and the vertical's m_v: m_0 = m_h a^2 / 3,
        # m_1 = m_h + m_v + 2 m_d / 3, m_2 = m_d / 24
        # (the struct's values are one env's: the kernels copy it and set them from the per-env arrays)
        m_0: dtype
        m_1: dtype
        m_2: dtype
        dc_diag: dtype  # c_diag - c: the diagonal V hinge's friction less the top and bottom's mean [N m s]
        phi_latch: dtype  # phi_d [rad]
        dt_sub: dtype  # substep [s]
        control_dt: dtype  # control period [s]
        substeps: int
        max_dphi: dtype  # largest fold angle change of one RK4 step [rad] ...
        latch_zone: dtype  # ... and within this of phi_d [rad] ...
        fine_dphi: dtype  # ... at most this one [rad]

    @wp.func
    def inertia_terms(phi: dtype, p: Params):
        """M(phi), dM/dphi and dpsi/dphi from the rod endpoint velocities (module docstring).

        With w = 2a sin(phi/2) the section's width, w' = a cos(phi/2), w'' = -w/4 and
        g^2 = k_diag + w'^2 the squared radial offset of the diagonal hinge:
            M  = m_0 + m_1 w'^2 + m_2 w^2 w'^2 / g^2
            M' = w w' (-m_1/2 + m_2 ((2 w'^2 - w^2/2) / g^2 + w^2 w'^2 / (2 g^4)))
            psi' = w w' / sqrt((w^2 + h^2) g^2)
        one sin, one cos, one sqrt and two divisions per call (four calls per RK4 step).
        """
        half = dtype(0.5)
        w = dtype(2.0) * p.a * wp.sin(half * phi)
        w1 = p.a * wp.cos(half * phi)
        ww = w * w
        w1w1 = w1 * w1
        g2 = p.k_diag + w1w1
        inv_g2 = dtype(1.0) / g2
        r = ww * w1w1 * inv_g2
        m = p.m_0 + p.m_1 * w1w1 + p.m_2 * r
        dm = w * w1 * (p.m_2 * ((dtype(2.0) * w1w1 - half * ww) * inv_g2 + half * r * inv_g2) - half * p.m_1)
        dpsi = w * w1 / wp.sqrt((ww + p.h * p.h) * g2)
        return m, dm, dpsi

    @wp.func
    def acceleration(phi: dtype, phidot: dtype, torque: dtype, friction: dtype, p: Params) -> dtype:
        m, dm, dpsi = inertia_terms(phi, p)
        q_u = torque * (dtype(2.0) + dpsi)
        # c (2 + psi'^2) with the diagonal hinge's difference added only where there is one, so
        # that alike hinges compute exactly what a single coefficient does
        c_rate = friction * (dtype(2.0) + dpsi * dpsi)
        if p.dc_diag != dtype(0.0):
            c_rate = c_rate + p.dc_diag * dpsi * dpsi
        q_f = -c_rate * phidot
        return (q_u + q_f - dtype(0.5) * dm * phidot * phidot) / m

    @wp.func
    def rk4(phi: dtype, phidot: dtype, torque: dtype, friction: dtype, dt: dtype, p: Params):
        k1x = phidot
        k1v = acceleration(phi, phidot, torque, friction, p)
        hdt = dtype(0.5) * dt
        k2x = phidot + hdt * k1v
        k2v = acceleration(phi + hdt * k1x, k2x, torque, friction, p)
        k3x = phidot + hdt * k2v
        k3v = acceleration(phi + hdt * k2x, k3x, torque, friction, p)
        k4x = phidot + dt * k3v
        k4v = acceleration(phi + dt * k3x, k4x, torque, friction, p)
        sixth = dt / dtype(6.0)
        return (
            phi + sixth * (k1x + dtype(2.0) * k2x + dtype(2.0) * k3x + k4x),
            phidot + sixth * (k1v + dtype(2.0) * k2v + dtype(2.0) * k3v + k4v),
        )

    @wp.func
    def split_of(x: dtype, v: dtype, p: Params) -> int:
        """Into how many RK4 steps the substep from (x, v) is split: none turns the fold by more than
        max_dphi, or fine_dphi where the substep may reach the latch zone (docs/model.md section 1.7)."""
        max_dphi = p.max_dphi
        if x + wp.abs(v) * p.dt_sub >= p.phi_latch - p.latch_zone:
            max_dphi = p.fine_dphi
        return wp.clamp(int(wp.ceil(wp.abs(v) * p.dt_sub / max_dphi)), 1, MAX_SPLIT)

    @wp.func
    def latch_in_step(x: dtype, v: dtype, xn: dtype, u: dtype, c: dtype, h: dtype, p: Params):
        """The RK4 step of length h from (x, v) crosses phi_d (it ends at xn): the time tau into it
        at which phi(tau) = phi_d, by Newton on the step length from a linear guess
        (dphi/dtau = phidot(tau)), and the rate there (docs/model.md section 1.6)."""
        tau = h * (p.phi_latch - x) / (xn - x)
        for it in range(LATCH_NEWTON_ITERATIONS):
            xt, vt = rk4(x, v, u, c, tau, p)
            tau = wp.clamp(tau - (xt - p.phi_latch) / vt, dtype(0.0), h)
        xt, vt = rk4(x, v, u, c, tau, p)
        return tau, vt

    @wp.func
    def env_params(
        p: Params,
        i: int,
        m_0: wp.array(dtype=dtype),
        m_1: wp.array(dtype=dtype),
        m_2: wp.array(dtype=dtype),
        dc_diag: wp.array(dtype=dtype),
    ):
        """Env i's copy of the constants; an array of length 1 is shared by every env."""
        q = p
        q.m_0 = m_0[wp.min(i, m_0.shape[0] - 1)]
        q.m_1 = m_1[wp.min(i, m_1.shape[0] - 1)]
        q.m_2 = m_2[wp.min(i, m_2.shape[0] - 1)]
        q.dc_diag = dc_diag[wp.min(i, dc_diag.shape[0] - 1)]
        return q

    @wp.func
    def control_step(p: Params, torque: dtype, c: dtype, x: dtype, v: dtype, t0: dtype):
        """One control period of an unlatched section from (x, v) at t0 under `torque` [N m]
        (negative: none, a cable can only pull) and friction c: (phi, phidot, latched, t_latch,
        phidot at the latch) at its end; latched, phi is phi_d and phidot 0."""
        u = wp.max(torque, dtype(0.0))
        for s in range(p.substeps):
            # A fast substep is split so that no RK4 step turns the fold by more than max_dphi; near
            # straight the diagonal V's geometry changes over ~sqrt(k_diag)/a = 0.03 rad, so there
            # the steps are finer still. Slow deployments (the controlled ones) take one step.
            n_fine = split_of(x, v, p)
            h = p.dt_sub / dtype(n_fine)
            for j in range(n_fine):
                xn, vn = rk4(x, v, u, c, h, p)
                if xn >= p.phi_latch:
                    # the crossing lies inside this step: the latch, perfectly plastic, ends the motion
                    tau, vt = latch_in_step(x, v, xn, u, c, h, p)
                    return p.phi_latch, dtype(0.0), 1, t0 + dtype(s) * p.dt_sub + dtype(j) * h + tau, vt
                x = xn
                v = vn
        return x, v, 0, dtype(-1.0), dtype(0.0)

    @wp.kernel(module="unique", module_options=_KERNEL_OPTIONS)
    def step_kernel(
        p_shared: Params,
        friction_nms: wp.array(dtype=dtype),
        m_0: wp.array(dtype=dtype),
        m_1: wp.array(dtype=dtype),
        m_2: wp.array(dtype=dtype),
        dc_diag_nms: wp.array(dtype=dtype),
        torque_nm: wp.array(dtype=dtype),
        phi_rad: wp.array(dtype=dtype),
        phidot_rad_s: wp.array(dtype=dtype),
        latched: wp.array(dtype=wp.int32),
        step_count: wp.array(dtype=wp.int32),
        t_latch_s: wp.array(dtype=dtype),
        phidot_latch_rad_s: wp.array(dtype=dtype),
    ):
        i = wp.tid()
        k = step_count[i]
        step_count[i] = k + 1
        if latched[i] != 0:
            return
        # env i's constants (its rod masses and diagonal hinge), torque and friction
        p = env_params(p_shared, i, m_0, m_1, m_2, dc_diag_nms)
        x, v, did_latch, t_latch, v_latch = control_step(
            p, torque_nm[i], friction_nms[i], phi_rad[i], phidot_rad_s[i], dtype(k) * p.control_dt
        )
        phi_rad[i] = x
        phidot_rad_s[i] = v
        if did_latch != 0:
            latched[i] = 1
            t_latch_s[i] = t_latch
            phidot_latch_rad_s[i] = v_latch

    @wp.kernel(module="unique", module_options=_KERNEL_OPTIONS)
    def reset_kernel(
        mask: wp.array(dtype=wp.int32),
        phi0_rad: wp.array(dtype=dtype),
        phi_rad: wp.array(dtype=dtype),
        phidot_rad_s: wp.array(dtype=dtype),
        latched: wp.array(dtype=wp.int32),
        step_count: wp.array(dtype=wp.int32),
        t_latch_s: wp.array(dtype=dtype),
        phidot_latch_rad_s: wp.array(dtype=dtype),
    ):
        i = wp.tid()
        if mask[i] == 0:
            return
        phi_rad[i] = phi0_rad[i]
        phidot_rad_s[i] = dtype(0.0)
        latched[i] = 0
        step_count[i] = 0
        t_latch_s[i] = dtype(-1.0)
        phidot_latch_rad_s[i] = dtype(0.0)

    @wp.kernel(module="unique", module_options=_KERNEL_OPTIONS)
    def inertia_kernel(
        p_shared: Params,
        env: int,
        m_0: wp.array(dtype=dtype),
        m_1: wp.array(dtype=dtype),
        m_2: wp.array(dtype=dtype),
        dc_diag_nms: wp.array(dtype=dtype),
        phi: wp.array(dtype=dtype),
        out: wp.array2d(dtype=dtype),
    ):
        i = wp.tid()
        m, dm, dpsi = inertia_terms(phi[i], env_params(p_shared, env, m_0, m_1, m_2, dc_diag_nms))
        out[i, 0] = m
        out[i, 1] = dm
        out[i, 2] = dpsi

    return SectionKernels(Params, step_kernel, reset_kernel, inertia_kernel, env_params, control_step)


@dataclass
class SectionModel:
    """Constants of the section and its per-env parameters.

    `friction_nms`: per env, the mean viscous friction c of the top and bottom V hinges [N m s];
    `diag_friction_delta_nms`: c_diag - c, the diagonal V hinge's difference; `inertia_m0_kgm2`,
    `inertia_m1_kg`, `inertia_m2_kg`: M(phi)'s coefficients from the rod masses
    (`inertia_coefficients`). Each of the last four has one value per env, or one value shared
    by every env (length 1: the nominal section, which costs the kernel no memory traffic).
    """

    geometry: SectionGeometry
    friction_nms: wp.array
    dtype: type
    device: str
    diag_friction_delta_nms: wp.array = None
    inertia_m0_kgm2: wp.array = None
    inertia_m1_kg: wp.array = None
    inertia_m2_kg: wp.array = None

    def __post_init__(self):
        shared = lambda v: _as_array([v], 1, self.dtype, self.device, "model parameter")  # noqa: E731
        if self.diag_friction_delta_nms is None:
            self.diag_friction_delta_nms = shared(0.0)
        if self.inertia_m0_kgm2 is None:
            m = inertia_coefficients(self.geometry)
            self.inertia_m0_kgm2, self.inertia_m1_kg, self.inertia_m2_kg = (shared(v) for v in m)

    @property
    def num_envs(self) -> int:
        return self.friction_nms.shape[0]

    def env_arrays(self) -> list:
        return [self.inertia_m0_kgm2, self.inertia_m1_kg, self.inertia_m2_kg, self.diag_friction_delta_nms]

    def params(self):
        """The shared constants (the kernels take m_0, m_1, m_2 and dc_diag from `env_arrays`)."""
        g = self.geometry
        p = make_kernels(self.dtype).Params()
        p.a = g.horizontal_half_m
        p.h = g.height_m
        p.k_diag = g.diagonal_half_m**2 - g.height_m**2 / 4.0 - g.horizontal_half_m**2
        p.m_0, p.m_1, p.m_2 = inertia_coefficients(g)
        p.dc_diag = 0.0
        p.phi_latch = g.phi_latch_rad
        p.dt_sub = g.control_dt_s / g.substeps
        p.control_dt = g.control_dt_s
        p.substeps = g.substeps
        p.max_dphi = 0.02
        p.latch_zone = 0.2
        p.fine_dphi = 0.03 * math.sqrt(p.k_diag) / g.horizontal_half_m
        return p


def rod_mass_weights(geometry: SectionGeometry) -> np.ndarray:
    """W, shape (3, 8), float64: (m_0, m_1, m_2) of M(phi) = W @ f for rod mass factors f (ROD_NAMES order).

    M(phi) = m_0 + m_1 w'^2 + m_2 w^2 w'^2 / g^2 is linear in the rod masses. Per rod, from
    T = m/6 (|vP|^2 + vP.vQ + |vQ|^2) with |v_Ht|^2 = a^2/4 and v_B1 = w' (at phidot = 1): a
    horizontal half from the fixed left vertical to its V hinge gives m a^2/12, one from the V
    hinge to the moving right vertical m a^2/12 + m w'^2/2, the right vertical m w'^2, the
    diagonal halves m/3 |v_Hd|^2 = m/3 (w'^2/4 + w^2 w'^2 / (16 g^2)), the upper one (to the
    moving vertical) plus m w'^2/2. The left vertical is fixed and adds nothing.
    """
    g = geometry
    m_h, m_d, m_v = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg
    a2 = g.horizontal_half_m**2
    w = np.zeros((3, len(ROD_NAMES)))
    col = {name: k for k, name in enumerate(ROD_NAMES)}
    for name in ("top_left", "top_right", "bottom_left", "bottom_right"):
        w[0, col[name]] = m_h * a2 / 12.0
    w[1, col["top_right"]] = w[1, col["bottom_right"]] = m_h / 2.0
    w[1, col["vertical_right"]] = m_v
    w[1, col["diagonal_lower"]] = m_d / 12.0
    w[1, col["diagonal_upper"]] = m_d / 12.0 + m_d / 2.0
    w[2, col["diagonal_lower"]] = w[2, col["diagonal_upper"]] = m_d / 48.0
    return w


def inertia_coefficients(geometry: SectionGeometry, rod_mass_factors=None):
    """(m_0, m_1, m_2) of M(phi), float64: the nominal rods' (as the kernels always computed them),
    or, given each rod's mass over its nominal mass, shape (..., 8) in ROD_NAMES order,
    `rod_mass_weights(geometry) @ f` with results of shape (...)."""
    g = geometry
    if rod_mass_factors is None:
        m_h, m_d, m_v = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg
        return m_h * g.horizontal_half_m**2 / 3.0, m_h + m_v + 2.0 * m_d / 3.0, m_d / 24.0
    f = np.asarray(rod_mass_factors, dtype=np.float64)
    if f.shape[-1:] != (len(ROD_NAMES),):
        raise ValueError(f"rod_mass_factors must have {len(ROD_NAMES)} columns (ROD_NAMES), got shape {f.shape}")
    bad = ~np.isfinite(f) | (f <= 0.0)
    if bad.any():
        raise ValueError(f"rod_mass_factors must be finite and > 0, got {f[bad][0]}")
    return combine_rod_masses(rod_mass_weights(g), f)


def combine_rod_masses(weights, factors):
    """(m_0, m_1, m_2) = weights @ factors over the last axis, summed rod by rod in ROD_NAMES order
    (numpy or torch; the same order for every env, so an env's values do not depend on the batch)."""
    out = []
    for k in range(3):
        acc = factors[..., 0] * float(weights[k, 0])
        for j in range(1, len(ROD_NAMES)):
            acc = acc + factors[..., j] * float(weights[k, j])
        out.append(acc)
    return tuple(out)


@dataclass
class SectionState:
    """Per-env state. `t_latch_s` is -1 until the env latches; `step_count` counts control steps."""

    phi_rad: wp.array
    phidot_rad_s: wp.array
    latched: wp.array
    step_count: wp.array
    t_latch_s: wp.array
    phidot_latch_rad_s: wp.array

    def arrays(self):
        return [self.phi_rad, self.phidot_rad_s, self.latched, self.step_count, self.t_latch_s, self.phidot_latch_rad_s]


@dataclass
class SectionControl:
    """Per-env torque at each of the three V hinges [N m]; negative values act as zero."""

    torque_nm: wp.array


def _as_array(values, n, dtype, device, name):
    arr = np.broadcast_to(np.asarray(values, dtype=np.float64), (n,))
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr[~np.isfinite(arr)][0]}")
    return wp.array(arr.astype(wp.dtype_to_numpy(dtype)), dtype=dtype, device=device)


def _rows(values, n, k, name):
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape not in ((k,), (1, k), (n, k)):
        raise ValueError(f"{name} must have shape ({n}, {k}) or ({k},), got {arr.shape}")
    return np.broadcast_to(arr, (n, k))


def make_model(
    geometry: SectionGeometry,
    num_envs: int,
    friction_nms=0.001,
    dtype=wp.float32,
    device: str = "cpu",
    hinge_friction_nms=None,
    rod_mass_factors=None,
) -> SectionModel:
    """A model of `num_envs` sections.

    `friction_nms`: c at each of the three V hinges, a scalar or one value per env. Or
    `hinge_friction_nms` in its place: per env (top, diagonal, bottom) hinge coefficients, shape
    (num_envs, 3) or (3,). `rod_mass_factors`: None (nominal) or each rod's mass over its nominal
    mass, shape (num_envs, 8) or (8,), in ROD_NAMES order.
    """
    if int(num_envs) < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    delta = None
    if hinge_friction_nms is not None:
        hinges = _rows(hinge_friction_nms, num_envs, 3, "hinge_friction_nms")
        bad = ~np.isfinite(hinges) | (hinges < 0.0)
        if bad.any():
            raise ValueError(f"hinge_friction_nms must be finite and >= 0, got {hinges[bad][0]}")
        friction_nms = 0.5 * (hinges[:, 0] + hinges[:, 2])
        delta = _as_array(hinges[:, 1] - friction_nms, num_envs, dtype, device, "hinge_friction_nms")
    friction = np.broadcast_to(np.asarray(friction_nms, dtype=np.float64), (num_envs,))
    check_friction(friction, geometry)
    if hinge_friction_nms is not None:
        check_friction(hinges, geometry, "hinge_friction_nms")
    inertia = {}
    if rod_mass_factors is not None:
        factors = _rows(rod_mass_factors, num_envs, len(ROD_NAMES), "rod_mass_factors")
        m = inertia_coefficients(geometry, factors)
        inertia = {
            k: _as_array(v, num_envs, dtype, device, "rod_mass_factors")
            for k, v in zip(("inertia_m0_kgm2", "inertia_m1_kg", "inertia_m2_kg"), m)
        }
    return SectionModel(
        geometry,
        _as_array(friction, num_envs, dtype, device, "friction_nms"),
        dtype,
        device,
        diag_friction_delta_nms=delta,
        **inertia,
    )


def make_state(model: SectionModel, phi0_rad=None) -> SectionState:
    """A state at rest at `phi0_rad` (scalar or per env; default: the geometry's phi0)."""
    n, dtype, device = model.num_envs, model.dtype, model.device
    phi0 = model.geometry.phi0_rad if phi0_rad is None else phi0_rad
    check_phi0(phi0)
    z = lambda dt: wp.zeros(n, dtype=dt, device=device)  # noqa: E731
    state = SectionState(
        _as_array(phi0, n, dtype, device, "phi0_rad"), z(dtype), z(wp.int32), z(wp.int32), z(dtype), z(dtype)
    )
    state.t_latch_s.fill_(-1.0)
    return state


def make_control(model: SectionModel) -> SectionControl:
    return SectionControl(wp.zeros(model.num_envs, dtype=model.dtype, device=model.device))


def check_phi0(phi0_rad) -> None:
    phi0 = np.asarray(phi0_rad, dtype=np.float64)
    bad = ~np.isfinite(phi0) | (phi0 <= 0.0) | (phi0 >= math.pi)
    if bad.any():
        raise ValueError(f"phi0 must lie in (0, 180) deg, got {math.degrees(phi0[bad].flat[0]):g} deg")


def step(model: SectionModel, state: SectionState, control: SectionControl) -> None:
    """Advance every env by one control period, in place (capturable in a CUDA graph)."""
    kernel = make_kernels(model.dtype).step
    wp.launch(
        kernel,
        dim=model.num_envs,
        inputs=[model.params(), model.friction_nms, *model.env_arrays(), control.torque_nm, *state.arrays()],
        device=model.device,
    )


def reset(model: SectionModel, state: SectionState, mask: wp.array, phi0_rad: wp.array) -> None:
    """Put the envs where `mask` (int32) is nonzero back at rest at `phi0_rad` (per env)."""
    kernel = make_kernels(model.dtype).reset
    wp.launch(kernel, dim=model.num_envs, inputs=[mask, phi0_rad, *state.arrays()], device=model.device)


def inertia_terms(model: SectionModel, phi_rad, env: int = 0) -> np.ndarray:
    """[M, dM/dphi, dpsi/dphi] of env `env` at each angle of `phi_rad`, shape (n, 3) (for checks and plots)."""
    kernel = make_kernels(model.dtype).inertia
    phi = wp.array(
        np.asarray(phi_rad, dtype=wp.dtype_to_numpy(model.dtype)).ravel(), dtype=model.dtype, device=model.device
    )
    out = wp.zeros((phi.shape[0], 3), dtype=model.dtype, device=model.device)
    wp.launch(
        kernel, dim=phi.shape[0], inputs=[model.params(), int(env), *model.env_arrays(), phi, out], device=model.device
    )
    return out.numpy()


def section_rollout(
    torque_nm_per_step,
    friction_nms: float,
    phi0_rad: float | None = None,
    device: str = "cpu",
    dtype=None,
    geometry: SectionGeometry | None = None,
    on_state=None,
) -> dict:
    """Run one section open loop; one torque per control step [N m] (`truss-rollout`).

    `on_state(k, state, control)`, if given, is called at t = 0 (k = 0, the control's torque zero)
    and after every control step k = 1..n with the step's control, as the run goes (as
    kernels.ring.ring_rollout's): a logger that writes as it is called keeps everything up to an
    interruption.

    Returns {t_s, phi_rad, phidot_rad_s, latched} with one entry per control step boundary
    (len = steps + 1, from t = 0), and t_latch_s, phidot_latch_rad_s (None if it never latched).
    """
    geometry = geometry or load_section()
    torque = np.asarray(torque_nm_per_step, dtype=np.float64)
    if torque.ndim != 1 or np.any(~np.isfinite(torque)) or np.any(torque < 0):
        bad = torque[~np.isfinite(torque) | (torque < 0)]
        raise ValueError(f"torque_nm must be finite and >= 0, got {bad[0] if bad.size else torque!r}")
    limit = max_torque_nm(geometry)
    if np.any(torque > limit):
        raise ValueError(
            f"torque_nm must be <= {limit:g} N m ({MAX_TORQUE_U_MAX:g} u_max, where the "
            f"integrator is accurate), got {torque[torque > limit][0]!r}"
        )
    model = make_model(geometry, 1, friction_nms, dtype=dtype or wp.float64, device=device)
    state = make_state(model, phi0_rad)
    control = make_control(model)
    n = torque.shape[0]
    phi, phidot, latched = np.empty(n + 1), np.empty(n + 1), np.zeros(n + 1, dtype=bool)
    phi[0], phidot[0] = state.phi_rad.numpy()[0], 0.0
    if on_state is not None:
        on_state(0, state, control)
    for k in range(n):
        control.torque_nm.fill_(float(torque[k]))
        step(model, state, control)
        phi[k + 1] = state.phi_rad.numpy()[0]
        phidot[k + 1] = state.phidot_rad_s.numpy()[0]
        latched[k + 1] = bool(state.latched.numpy()[0])
        if on_state is not None:
            on_state(k + 1, state, control)
    done = bool(state.latched.numpy()[0])
    return {
        "t_s": np.arange(n + 1) * geometry.control_dt_s,
        "phi_rad": phi,
        "phidot_rad_s": phidot,
        "latched": latched,
        "t_latch_s": float(state.t_latch_s.numpy()[0]) if done else None,
        "phidot_latch_rad_s": float(state.phidot_latch_rad_s.numpy()[0]) if done else None,
    }


def psi_rad(geometry: SectionGeometry, phi_rad):
    """Interior angle of the diagonal V, psi = 2 asin(d / 2b) (numpy, for work and plots)."""
    w = 2.0 * geometry.horizontal_half_m * np.sin(0.5 * np.asarray(phi_rad, dtype=np.float64))
    d = np.sqrt(w * w + geometry.height_m**2)
    return 2.0 * np.arcsin(d / (2.0 * geometry.diagonal_half_m))


ROD_NAMES = (
    "vertical_left",
    "vertical_right",
    "top_left",
    "top_right",
    "bottom_left",
    "bottom_right",
    "diagonal_lower",
    "diagonal_upper",
)


def rod_endpoints(geometry: SectionGeometry, phi_rad) -> np.ndarray:
    """Rod endpoints of the section at fold angle(s) phi: shape (..., 8, 2, 3) [m], rods in ROD_NAMES order.

    Frame of docs/model.md section 1.1: x along the bay, z along the height, y radial toward the ring axis; the V
    hinges fold outward (-y). The left vertical stands at x = 0.
    """
    a, b, h = geometry.horizontal_half_m, geometry.diagonal_half_m, geometry.height_m
    phi = np.asarray(phi_rad, dtype=np.float64)
    w = 2.0 * a * np.sin(0.5 * phi)
    zero = np.zeros_like(phi)
    hinge_y = -a * np.cos(0.5 * phi)
    diag_y = -np.sqrt(np.maximum(b * b - (w * w + h * h) / 4.0, 0.0))
    p = lambda x, y, z: np.stack(np.broadcast_arrays(x, y, z), axis=-1)  # noqa: E731
    a0, b0 = p(zero, zero, zero), p(zero, zero, zero + h)
    a1, b1 = p(w, zero, zero), p(w, zero, zero + h)
    ht, hb = p(w / 2, hinge_y, zero + h), p(w / 2, hinge_y, zero)
    hd = p(w / 2, diag_y, zero + h / 2)
    rods = [(a0, b0), (a1, b1), (b0, ht), (ht, b1), (a0, hb), (hb, a1), (a0, hd), (hd, b1)]
    return np.stack([np.stack(r, axis=-2) for r in rods], axis=-3)
