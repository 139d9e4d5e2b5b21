"""Where the integrators hold: the bounds on the physics inputs, one definition each.

Every path a value enters by (a flag, section.toml, ring.toml, a ring-control file, a case
file's [mismatch], policy.json, run.json) checks it against the function here, so a bound is
never checked on one path and not on another. No Warp here: the commands check their numbers
before the kernels load.

- friction: RK4 on the friction term alone is stable for lambda h < 2.785, lambda = c (2 + psi'^2) / M;
  a slow fold is not split, so h is a whole substep, and lambda is largest near straight (M
  smallest): c <= 0.0056 N m s at one 0.05 s substep (3.7 times the paper's largest friction).
  Above it a hinge coasting near straight oscillates and grows (c = 0.01: 0.001 -> 0.06 rad/s).
  docs/integrator-bounds.md.
- torque: the first RK4 step from rest is not split (the split follows the velocity), so the
  torque must be moderate: up to 100 u_max the latch time is within 1.1e-5 s and the latch
  velocity within 1e-4 of solve_ivp (float64, c = 0 and 0.001); at 1000 u_max it is 2 ms late.
  A ring hinge's torque is its pulley radius times the tension arriving there: the same bound
  holds for the largest radius at T_max (0.2 N m: the ring agrees with 16 substeps to 1e-5 s
  there; at 1000 N on 0.01 m it "latches" at t = 0 with no speed).
- substeps: see MAX_SUBSTEPS; the cable's friction: see MAX_CAPSTAN_MU.
"""

from __future__ import annotations

import math

import numpy as np

RK4_STABLE_FRACTION = 0.9  # of RK4's stability limit 2.785 on the negative real axis
MAX_TORQUE_U_MAX = 100.0

# RK4's error falls as substeps^-4: at one substep a latch is already within 1e-5 s of solve_ivp
# (docs/integrator-bounds.md), at 64 the truncation error is 1.7e7 times smaller, far under the
# rounding that every further step adds in float32. More only cost time: a control step costs in
# proportion (64 substeps: a 300-step episode is 19200 RK4 steps per env; 10^5 made one ring
# rollout take minutes), and 64 already raise the friction bound to 0.36 N m s, 240 times the
# paper's largest friction.
MAX_SUBSTEPS = 64

# A cable's mu_p (T_out = T_in exp(-mu_p beta) per pulley): above 1 less than exp(-3 pi / 2) =
# 0.9 % of the tension is left past one section's three pulleys at 90 deg wrap, so nothing past the
# first section deploys, and along a long cable the tension factors fall through float32's range
# (exp(-1 x pi/2 x 72) = 1e-49 at the end of one cable over 24 sections) into zeros and subnormals.
# Real pulleys with bearings have 0.01 to 0.05 (assets/ring.toml: 0.01).
MAX_CAPSTAN_MU = 1.0

# The largest motor tension [N] a design may have: float32 holds the tensions, the work and the
# rewards built from them with room to spare (T^2 terms); the hinge-torque bound (check_hinge_torque)
# is the tighter one for any real pulley.
MAX_TENSION_N = 1000.0


def max_friction_nms(geometry, substeps: int | None = None) -> float:
    """The largest hinge friction [N m s] at which an unsplit RK4 substep stays stable (see
    RK4_STABLE_FRACTION); `substeps` per control period, default the geometry's."""
    g = geometry
    n = g.substeps if substeps is None else int(substeps)
    phi = np.linspace(0.0, math.pi, 2049)
    a, h = g.horizontal_half_m, g.height_m
    k_diag = g.diagonal_half_m**2 - h**2 / 4.0 - a**2
    w, w1 = 2.0 * a * np.sin(0.5 * phi), a * np.cos(0.5 * phi)
    g2 = k_diag + w1 * w1
    m_h, m_d, m_v = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg
    m = m_h * a * a / 3.0 + (m_h + m_v + 2.0 * m_d / 3.0) * w1 * w1 + (m_d / 24.0) * w * w * w1 * w1 / g2
    dpsi = w * w1 / np.sqrt((w * w + h * h) * g2)
    rate_per_c = np.max((2.0 + dpsi * dpsi) / m)
    return RK4_STABLE_FRACTION * 2.785 / (rate_per_c * g.control_dt_s / n)


def max_torque_nm(geometry) -> float:
    """The largest hinge torque [N m] the integrator is accurate for (MAX_TORQUE_U_MAX)."""
    return MAX_TORQUE_U_MAX * geometry.u_max_nm


def check_friction(friction_nms, geometry, name: str = "friction_nms", substeps: int | None = None) -> None:
    """ValueError naming the first friction that is not finite, negative or above max_friction_nms."""
    friction = np.atleast_1d(np.asarray(friction_nms, dtype=np.float64))
    bad = ~np.isfinite(friction) | (friction < 0.0)
    if bad.any():
        raise ValueError(f"{name} must be finite and >= 0, got {friction[bad][0]}")
    limit = max_friction_nms(geometry, substeps)
    if (friction > limit).any():
        raise ValueError(
            f"{name} must be <= {limit:.4g} N m s (above it an RK4 step of the hinge is "
            f"unstable; more substeps allow more), got {friction[friction > limit][0]:g}"
        )


def check_substeps(substeps, name: str = "substeps") -> None:
    """ValueError unless `substeps` is a whole number in [1, MAX_SUBSTEPS]."""
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)):
        raise ValueError(f"{name} must be an integer in [1, {MAX_SUBSTEPS}], got {substeps!r}")
    if not 1 <= substeps <= MAX_SUBSTEPS:
        raise ValueError(
            f"{name} must lie in [1, {MAX_SUBSTEPS}] (more only cost time: kernels/bounds.py), got {substeps!r}"
        )


def check_capstan_mu(mu, name: str = "capstan_mu") -> None:
    """ValueError naming the first mu_p (any shape) that is not finite, negative or above MAX_CAPSTAN_MU."""
    values = np.atleast_1d(np.asarray(mu, dtype=np.float64))
    bad = ~np.isfinite(values) | (values < 0.0) | (values > MAX_CAPSTAN_MU)
    if bad.any():
        raise ValueError(
            f"{name} must lie in [0, {MAX_CAPSTAN_MU:g}] (a cable past it drives no more than its first "
            f"section: kernels/bounds.py), got {values[bad][0]:g}"
        )


def check_hinge_torque(largest_radius_m: float, tension_max_n: float, geometry, name: str) -> None:
    """ValueError where the largest pulley radius at the full motor tension gives a hinge more
    torque than the integrator is accurate for (max_torque_nm), or the tension exceeds MAX_TENSION_N."""
    if not (math.isfinite(tension_max_n) and 0 < tension_max_n <= MAX_TENSION_N):
        raise ValueError(f"{name}: tension_max_n must lie in (0, {MAX_TENSION_N:g}] N, got {tension_max_n!r}")
    torque, limit = largest_radius_m * tension_max_n, max_torque_nm(geometry)
    if not torque <= limit:
        raise ValueError(
            f"{name}: tension_max_n {tension_max_n:g} N on the largest pulley radius {largest_radius_m:.4g} m gives a "
            f"hinge torque of {torque:.4g} N m, above the {limit:g} N m ({MAX_TORQUE_U_MAX:g} u_max) the integrator "
            f"is accurate for"
        )
