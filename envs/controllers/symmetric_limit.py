"""The symmetric limit: the shortest deployment of a pull-only ring that latches gently (truss-limit).

In the ring's symmetric mode (kernels/ring/symmetric.py; docs/model.md section 2.20) the cable
cannot brake the whip of the opening ring, so every deployment that latches at <= v_end stays
under the coast limit. The fastest one pulls with T_max from rest until its rate meets the limit,
then coasts on it (fastest_gentle_deployment); lowest_friction_on_time finds the friction below
which even that one is late.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kernels.ring.symmetric import SymmetricMode, coast_limit

# the longest pull fastest_gentle_deployment follows before it calls the tension too weak [s]
MAX_PULL_S = 60.0


@dataclass(frozen=True)
class GentleDeployment:
    """The shortest deployment from rest in the symmetric mode latching at <= v_end: the full
    tension up to phi_switch, then coasting on the limit."""

    friction_nms: float
    v_end_rad_s: float
    time_s: float  # from rest at phi0 to the latch
    phi_switch_rad: float
    rate_switch_rad_s: float


def fastest_gentle_deployment(
    mode: SymmetricMode, friction_nms: float, v_end_rad_s: float, phi0_rad: float, tension_n: float | None = None
) -> GentleDeployment:
    """Pull with `tension_n` (default T_max) from rest at phi0 until the rate meets the coast
    limit, then coast on it to the latch; the time of the two together."""
    tension = mode.tension_max_n if tension_n is None else float(tension_n)
    if not (phi0_rad >= mode.phi_rad[0] and phi0_rad < mode.phi_latch_rad):
        raise ValueError(f"phi0_rad must lie in [{mode.phi_rad[0]:.4g}, {mode.phi_latch_rad:.4g}), got {phi0_rad!r}")
    if not (math.isfinite(tension) and tension > 0):
        raise ValueError(f"tension_n must be > 0 (a cable at rest does not open the ring), got {tension_n!r}")
    limit = coast_limit(mode, friction_nms, v_end_rad_s)
    # the pull, in time (it starts at rest, where phi' is no coordinate): semi-implicit steps
    dt = 1e-4
    phi, rate, t = float(phi0_rad), 0.0, 0.0
    while rate < np.interp(phi, mode.phi_rad, limit):
        inertia = mode.at("inertia_kg_m2", phi)
        torque = tension * mode.at("torque_arm_m", phi) - friction_nms * mode.at("friction_factor", phi) * rate
        rate += dt * (torque - 0.5 * mode.at("dinertia_kg_m2", phi) * rate * rate) / inertia
        phi += dt * rate
        t += dt
        if phi >= mode.phi_rad[-1]:
            break
        if t > MAX_PULL_S:
            raise ValueError(f"tension_n = {tension:g} N does not bring the ring to its limit in {MAX_PULL_S:g} s")
    # the coast, on the limit: dt = dphi / phi'
    keep = mode.phi_rad > phi
    grid = np.concatenate([[phi], mode.phi_rad[keep]])
    rates = np.concatenate([[np.interp(phi, mode.phi_rad, limit)], limit[keep]])
    coast = float(np.sum(np.diff(grid) * 0.5 * (1.0 / rates[1:] + 1.0 / rates[:-1])))
    return GentleDeployment(float(friction_nms), float(v_end_rad_s), t + coast, phi, float(rate))


def lowest_friction_on_time(mode, deadline_s: float, v_end: float, phi0: float, low=1e-5, high=0.05) -> float:
    """The friction at which the shortest gentle deployment takes deadline_s (bisection in log c);
    nan if even `high` is slower."""

    def time_at(c):
        return fastest_gentle_deployment(mode, c, v_end, phi0).time_s

    if time_at(high) > deadline_s:
        return math.nan
    if time_at(low) <= deadline_s:
        return low
    for _ in range(20):  # a relative precision of 1e-4 over [low, high]
        mid = math.sqrt(low * high)
        low, high = (mid, high) if time_at(mid) > deadline_s else (low, mid)
    return high
