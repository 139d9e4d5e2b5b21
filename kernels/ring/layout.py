"""The ring's geometry and cable on the host, in numpy (docs/model.md sections 2.1-2.3, 2.6).

Section k points along e_k (`section_directions`); the verticals sit at p_k = p_0 + sum_{j<k} w_j e_j
(`ring_vertices`), and every rod endpoint follows (`ring_rod_endpoints`, for plots, logs and the
Newton reference). The cable: which motor drives each section and the tension factor at each pulley
(`cable_layout`), the pulley radii of the design (`pulley_radii`), the hinge torque per unit motor
tension (`cable_arms_m`) and what the step kernel reads of them (`cable_terms_of`).
"""

import math

import numpy as np

from kernels.bounds import check_capstan_mu
from kernels.geometry import SectionGeometry
from kernels.ring.params import RingParams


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


def motor_groups(params: RingParams) -> np.ndarray:
    """(motors, N) bool: the sections each motor's cable drives."""
    motor, _ = cable_layout(params)
    return np.stack([motor == m for m in range(params.num_motors)])


def section_factors(params: RingParams) -> np.ndarray:
    """(N,) the mean capstan factor of each section's three pulleys (tension there / motor's),
    times their radius over r_p (graded pulleys): the hinge torque is r_p f T."""
    return (pulley_radii(params) / params.pulley_radius_m * cable_layout(params)[1]).mean(axis=1)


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


def capstan_mu_array(capstan_mu, num_rings: int) -> np.ndarray:
    """Each ring's real mu_p, shape (num_rings,), from a scalar or one value per ring (checked)."""
    mu = np.asarray(capstan_mu, dtype=np.float64)
    if mu.ndim > 1 or (mu.ndim == 1 and mu.shape != (num_rings,)):
        raise ValueError(f"capstan_mu must be a scalar or one value per ring ({num_rings},), got shape {mu.shape}")
    bad = ~np.isfinite(mu) | (mu < 0.0)
    if bad.any():
        raise ValueError(f"capstan_mu must be finite and >= 0, got {float(mu[bad].flat[0])!r}")
    check_capstan_mu(mu)  # each ring's real cable, as the design's (kernels/bounds.py)
    return np.broadcast_to(mu, (num_rings,)).copy()


def cable_terms_of(radii: np.ndarray, factor: np.ndarray) -> np.ndarray:
    """What the step reads of each ring's cable, per section (R, N, 3): the hinge torque per unit
    motor tension at the top and bottom hinges together and at the diagonal one [m], and the
    tension factor at the top pulley (for tension_n). radii (N, 3) as pulley_radii, factor
    (R, N, 3) as cable_layout's (docs/model.md section 2.6)."""
    r_top, r_d, r_bot = radii[:, 0], radii[:, 1], radii[:, 2]
    f_top, f_d, f_bot = factor[..., 0], factor[..., 1], factor[..., 2]
    # one product where the two radii agree: a uniform cable rounds as it always did
    hb = np.where(r_top == r_bot, r_top * (f_top + f_bot), r_top * f_top + r_bot * f_bot)
    return np.stack([hb, r_d * f_d, f_top], axis=-1)


def cable_terms(params: RingParams, capstan_mu) -> np.ndarray:
    """(R, N, 3) the cable terms a RingModel holds (see cable_terms_of) for rings of the design
    `params` whose real cables have mu_p = capstan_mu (R,): what an env writes into
    `model.cable_terms` when it draws a new cable for a ring."""
    mu = capstan_mu_array(capstan_mu, int(np.size(capstan_mu)))
    return cable_terms_of(pulley_radii(params), cable_layout(params, mu)[1])
