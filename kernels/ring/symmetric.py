"""The ring's symmetric mode and what it allows a pull-only cable (docs/model.md section 2.20).

With every section at one angle phi the ring is regular and centred, and it has one degree of
freedom. Per section its equation is

    I(phi) phi'' + 1/2 I'(phi) phi'^2 = tau(phi) T - c c_f(phi) phi'

with I the ring's generalized inertia per section (the kinetic energy of phi' = 1, times 2 / N),
tau the hinge torque of one newton arriving at the section's pulleys, c the hinge friction and
c_f its factor (2 + psi'^2: top and bottom hinges, the diagonal through psi'). All three come
from the ring kernel's diagnostics in float64 on a grid of phi, so they are the kernel's own.

I falls some 400-fold from folded to straight: folded, the verticals move radially with the
hinges; straight, they hardly do. A ring left alone speeds up as it opens (the whip), and the
cable cannot brake it, since it only pulls. `coast_limit` is the highest rate at each phi from
which the ring, coasting, still latches no faster than v_end: every deployment in this mode that
latches at <= v_end stays at or under it (a pull only adds to the coasting rate); the shortest
such deployment rides it (envs/controllers/symmetric_limit.py).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from kernels.geometry import SectionGeometry
from kernels.ring.model import make_ring_control, make_ring_model, make_ring_state, ring_diagnostics
from kernels.ring.params import RingParams

# the grid: dense near straight, where I and the coast limit change fastest
GRID_POINTS = 1200
# the grid stays this far inside [phi_min, phi_latch) [rad] (what make_ring_state takes)
GRID_END_GAP_RAD = 1e-4


@dataclass(frozen=True)
class SymmetricMode:
    """The symmetric mode's terms on a grid of phi (ascending, phi0's side of the fold stop to
    just short of straight), per section."""

    phi_rad: np.ndarray
    inertia_kg_m2: np.ndarray  # I(phi)
    dinertia_kg_m2: np.ndarray  # I'(phi)
    friction_factor: np.ndarray  # c_f(phi): friction torque / (c phi')
    torque_arm_m: np.ndarray  # tau(phi): hinge torque per newton at the section's pulleys
    phi_latch_rad: float
    tension_max_n: float

    def at(self, name: str, phi_rad):
        """One term, interpolated at phi (clamped into the grid)."""
        return np.interp(phi_rad, self.phi_rad, getattr(self, name))


def symmetric_mode(geometry: SectionGeometry, params: RingParams, points: int = GRID_POINTS) -> SymmetricMode:
    """The terms of `params`' ring, read from the ring kernel (float64, CPU) on `points` angles
    from the fold stop to straight. The cable is taken lossless with uniform pulleys of r_p: tau
    is then the section's own arm, what a motor's tension gives where it arrives unreduced."""
    if points < 16:
        raise ValueError(f"points must be >= 16, got {points!r}")
    n = params.sections
    lossless = dataclasses.replace(
        params, capstan_mu=0.0, grading="uniform", design_capstan_mu=None, hinge_damper_nms=0.0
    )
    # s in [0, 1] -> phi: uniform in s, crowded near straight by the square
    s = np.linspace(0.0, 1.0, points)
    lo, hi = params.phi_min_rad + GRID_END_GAP_RAD, geometry.phi_latch_rad
    phi = hi - GRID_END_GAP_RAD - (hi - GRID_END_GAP_RAD - lo) * (1.0 - s) ** 2
    friction = 1.0  # per unit friction: the friction power at phi' = 1 is c_f
    model = make_ring_model(geometry, lossless, points, friction, dtype=wp.float64, device="cpu")
    state = symmetric_state(model, phi, np.ones(points))
    control = make_ring_control(model)
    control.tension_n.assign(np.ones((points, lossless.num_motors)))
    d = ring_diagnostics(model, state, control)
    inertia = 2.0 * d["kinetic_energy_j"] / n
    return SymmetricMode(
        phi_rad=phi,
        inertia_kg_m2=inertia,
        dinertia_kg_m2=np.gradient(inertia, phi, edge_order=2),
        friction_factor=d["friction_power_w"] / n,
        torque_arm_m=d["hinge_power_w"] / n,
        phi_latch_rad=float(geometry.phi_latch_rad),
        tension_max_n=float(params.tension_max_n),
    )


def symmetric_state(model, phi_rad, rate_rad_s):
    """A RingState of `model`'s rings in the symmetric mode: ring i at phi_rad[i] turning at
    rate_rad_s[i] (every section alike), with no linear momentum: vertex 0 moves radially with
    the ring's radius R = w / (2 sin(pi / N))."""
    phi = np.asarray(phi_rad, dtype=np.float64).reshape(model.num_rings)
    rate = np.asarray(rate_rad_s, dtype=np.float64).reshape(model.num_rings)
    n = model.num_sections
    state = make_ring_state(model, phi)
    state.phidot_rad_s.assign(np.repeat(rate[:, None], n, axis=1))
    pos = state.base_pos_m.numpy().astype(np.float64)
    radial = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    r_dot = model.geometry.horizontal_half_m * np.cos(0.5 * phi) * rate / (2.0 * math.sin(math.pi / n))
    state.base_vel_m_s.assign(radial * r_dot[:, None])
    return state


def _rk4(f, y, x0, x1):
    h = x1 - x0
    k1 = f(x0, y)
    k2 = f(x0 + 0.5 * h, y + 0.5 * h * k1)
    k3 = f(x0 + 0.5 * h, y + 0.5 * h * k2)
    k4 = f(x1, y + h * k3)
    return y + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rate_slope(mode: SymmetricMode, friction_nms: float, tension_n: float = 0.0):
    """d(phi')/d(phi) of the mode at (phi, phi'), for a tension T held: (tau T - c c_f phi' -
    1/2 I' phi'^2) / (I phi')."""

    def f(phi, rate):
        inertia = mode.at("inertia_kg_m2", phi)
        torque = tension_n * mode.at("torque_arm_m", phi) - friction_nms * mode.at("friction_factor", phi) * rate
        return (torque - 0.5 * mode.at("dinertia_kg_m2", phi) * rate * rate) / (inertia * rate)

    return f


def coast_limit(mode: SymmetricMode, friction_nms, v_end_rad_s: float, substeps: int = 8) -> np.ndarray:
    """On the mode's grid, the highest rate [rad/s] from which the coasting ring latches at no
    more than v_end_rad_s: integrated backwards from straight (RK4 between grid points).
    friction_nms: a scalar (result (P,)) or an array of frictions (result (F, P), all at once)."""
    c = np.asarray(friction_nms, dtype=np.float64)
    if not (np.all(np.isfinite(c)) and np.all(c >= 0)):
        raise ValueError(f"friction_nms must be finite and >= 0, got {friction_nms!r}")
    if not (math.isfinite(v_end_rad_s) and v_end_rad_s > 0):
        raise ValueError(f"v_end_rad_s must be finite and > 0, got {v_end_rad_s!r}")
    f = rate_slope(mode, c)
    phi = mode.phi_rad
    rate = np.empty(c.shape + phi.shape)
    rate[..., -1] = v_end_rad_s
    for j in range(len(phi) - 1, 0, -1):
        y = rate[..., j]
        xs = np.linspace(phi[j], phi[j - 1], substeps + 1)
        for a, b in zip(xs[:-1], xs[1:]):
            y = _rk4(f, y, a, b)
        rate[..., j - 1] = y
    return rate


def time_to_latch(mode: SymmetricMode, rate_rad_s: np.ndarray) -> np.ndarray:
    """On the grid, the time [s] from each phi to straight at the rates given there (..., P)."""
    inv = 1.0 / rate_rad_s
    pieces = np.diff(mode.phi_rad) * 0.5 * (inv[..., 1:] + inv[..., :-1])
    out = np.zeros_like(rate_rad_s)
    out[..., :-1] = np.cumsum(pieces[..., ::-1], axis=-1)[..., ::-1]
    return out
