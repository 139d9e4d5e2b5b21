"""The ring's symmetric mode (kernels/ring/symmetric.py) against the ring kernel itself.

The coast limit says: from a rate at or under it the coasting ring latches no faster than v_end,
from above it faster. The kernel, given those states, must agree; and the shortest gentle
deployment must lengthen as the friction falls (a pull-only cable brakes nothing).
"""

import math

import numpy as np
import pytest
import warp as wp

from envs.controllers.symmetric_limit import fastest_gentle_deployment
from kernels import ring
from kernels.geometry import load_section
from kernels.ring.symmetric import (
    coast_limit,
    symmetric_mode,
    symmetric_state,
    time_to_latch,
)

GEOMETRY = load_section()
PARAMS = ring.load_ring()


@pytest.fixture(scope="module")
def mode():
    return symmetric_mode(GEOMETRY, PARAMS)


def coast_in_kernel(friction_nms, phi_rad, rate_rad_s, steps=200):
    """Rings in the symmetric mode at (phi, rate), coasting (no tension), float64: latch rates."""
    params = ring.load_ring()
    model = ring.make_ring_model(GEOMETRY, params, len(phi_rad), friction_nms, dtype=wp.float64)
    state = symmetric_state(model, phi_rad, rate_rad_s)
    control = ring.make_ring_control(model)
    for _ in range(steps):
        ring.ring_step(model, state, control)
    latched = state.hinge_mode.numpy() == ring.MODE_LATCHED
    return latched.all(axis=1), state.phidot_latch_rad_s.numpy().max(axis=1)


def test_inertia_falls_as_the_ring_straightens(mode):
    # folded, the verticals move radially with the hinges; straight, they hardly do
    assert mode.inertia_kg_m2[0] > 100 * mode.inertia_kg_m2.min()
    assert np.all(mode.inertia_kg_m2 > 0)
    # the hinge friction: top and bottom at 1, the diagonal through psi'^2
    assert np.all((mode.friction_factor >= 2.0) & (mode.friction_factor < 3.0))
    # the cable's arm: r_top + r_bot + r_d psi' at a lossless cable
    assert np.all(np.abs(mode.torque_arm_m - 2 * PARAMS.pulley_radius_m) < PARAMS.pulley_radius_m)


def test_the_kernel_coasts_as_the_limit_says(mode):
    c, v_end = 0.001, 0.1
    limit = coast_limit(mode, c, v_end)
    phi = np.array([2.0, 2.6, 2.0, 2.6])
    on = np.interp(phi[:2], mode.phi_rad, limit)
    latched, v = coast_in_kernel(c, phi, np.concatenate([on, 1.3 * on]))
    assert latched.all()
    # on the limit: latches at v_end (within the kernel's latch zone and RK4: 1 % here)
    assert v[:2] == pytest.approx(v_end, rel=0.03)
    # 30 % above it: the ring's whip takes it well past v_end
    assert np.all(v[2:] > 2 * v_end)


def test_under_the_limit_the_coasting_ring_stops_short(mode):
    limit = coast_limit(mode, 0.001, 0.1)
    phi = np.array([2.3])
    latched, _ = coast_in_kernel(0.001, phi, 0.7 * np.interp(phi, mode.phi_rad, limit))
    assert not latched.any()


def test_the_shortest_gentle_deployment_lengthens_as_friction_falls(mode):
    times = [fastest_gentle_deployment(mode, c, 0.1, GEOMETRY.phi0_rad).time_s for c in (0.0005, 0.001, 0.0015)]
    assert times[0] > times[1] > times[2]
    # the limit's time is the pull plus the coast on it
    d = fastest_gentle_deployment(mode, 0.001, 0.1, GEOMETRY.phi0_rad)
    coast = np.interp(d.phi_switch_rad, mode.phi_rad, time_to_latch(mode, coast_limit(mode, 0.001, 0.1)))
    assert 0 < d.time_s - coast < 1.0
    # a tenth of the rate at the latch costs little time: the limit's rate is set far from straight
    slower = fastest_gentle_deployment(mode, 0.001, 0.01, GEOMETRY.phi0_rad)
    assert d.time_s < slower.time_s < 1.2 * d.time_s


def test_many_frictions_at_once_match_one_at_a_time(mode):
    both = coast_limit(mode, np.array([0.0007, 0.0012]), 0.05)
    assert both[1] == pytest.approx(coast_limit(mode, 0.0012, 0.05), rel=1e-12)


@pytest.mark.parametrize("bad", [-1e-3, math.nan])
def test_bad_friction_is_refused(mode, bad):
    with pytest.raises(ValueError, match="friction_nms"):
        coast_limit(mode, bad, 0.1)


def test_a_tension_too_weak_to_open_the_ring_is_refused(mode):
    with pytest.raises(ValueError, match="tension_n must be > 0"):
        fastest_gentle_deployment(mode, 0.001, 0.1, GEOMETRY.phi0_rad, tension_n=0.0)


def test_bad_phi0_is_refused(mode):
    with pytest.raises(ValueError, match="phi0_rad"):
        fastest_gentle_deployment(mode, 0.001, 0.1, math.pi)
