"""The ring kernel against an independent multibody model of a small ring in Newton.

Newton's ring (kernels/newton_ring.py) is built from rods, guides and loop closures and solved by
SolverSteel; the ring kernel (kernels/ring/) is the reduced formulation of docs/model.md section 2.
Under equal torques at every V hinge (a cable with no capstan loss) the floating ring opens
symmetrically, which a one-degree-of-freedom closed form checks as well; under unequal friction
the sections part, and the closure couples them.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from kernels import ring as R
from kernels.geometry import load_section
from kernels.newton_ring import cable_torques_nm, simulate_ring_newton

TOL_PHI_RAD = 5.0e-3  # Steel is first order in float32: it leads by ~dt/2 * phidot, ~1e-3 rad here


def torque_schedule_nm(geometry):
    """Full torque, a near coast, a push and a steady push (the symmetric 6-ring latches at 2.6 s)."""
    t = geometry.control_dt_s * np.arange(geometry.episode_steps)
    return geometry.u_max_nm * np.select([t < 0.4, t < 1.0, t < 1.6], [1.0, 0.1, 0.6], 0.3)


def ring_kernel_run(geometry, n, torque_nm, friction_nms):
    """The ring kernel (float64) under the same hinge torques: a cable tension u / r_p, no capstan loss."""
    params = R.RingParams(sections=n, capstan_mu=0.0)
    times = geometry.control_dt_s * np.arange(torque_nm.size + 1)
    tension = np.append(torque_nm, torque_nm[-1]) / params.pulley_radius_m
    run = R.ring_rollout(geometry, params, times, tension, friction_nms=np.reshape(friction_nms, (1, n)))
    return params, run["phi_rad"].T, np.nan_to_num(run["t_latch_s"], nan=-1.0)


def symmetric_ring_terms(g, n, phi):
    """Per section of the floating ring with all phi_k = phi: the inertia M and dpsi/dphi.

    Section 0's rods (its left vertical counted, the right one belonging to section 1) move with
    their local velocity plus that of vertex 0, which the regular N-gon carries along
    (-1/2, -cot(pi/N)/2) dw/dphi.
    """
    a, b, h = g.horizontal_half_m, g.diagonal_half_m, g.height_m
    w, w1 = 2 * a * math.sin(phi / 2), a * math.cos(phi / 2)
    y_d = math.sqrt(b * b - (w * w + h * h) / 4)  # radial offset of the diagonal hinge
    vel = lambda x, y: np.array([x, y, 0.0]) + [-0.5 * w1, -0.5 * w1 / math.tan(math.pi / n), 0.0]  # noqa: E731
    a0 = b0 = vel(0.0, 0.0)
    a1 = b1 = vel(w1, 0.0)
    hinge = vel(w1 / 2, 0.5 * a * math.sin(phi / 2))
    hinge_d = vel(w1 / 2, w * w1 / (4 * y_d))
    m_v, m_h, m_d = g.vertical_mass_kg, g.horizontal_half_mass_kg, g.diagonal_half_mass_kg
    rods = [
        (a0, b0, m_v),
        (b0, hinge, m_h),
        (hinge, b1, m_h),
        (a0, hinge, m_h),
        (hinge, a1, m_h),
        (a0, hinge_d, m_d),
        (hinge_d, b1, m_d),
    ]
    M = sum(m / 3 * (p @ p + p @ q + q @ q) for p, q, m in rods)
    return M, w * w1 / (math.hypot(w, h) * y_d)


def symmetric_ring_reference(g, n, torque_nm, friction_nms):
    """phi at each control instant and the latch time of the symmetric floating ring (solve_ivp)."""

    def rhs(t, y, u):
        phi, v = y
        M, dpsi = symmetric_ring_terms(g, n, phi)
        dM = (symmetric_ring_terms(g, n, phi + 1e-6)[0] - symmetric_ring_terms(g, n, phi - 1e-6)[0]) / 2e-6
        return [v, (u * (2 + dpsi) - friction_nms * (2 + dpsi * dpsi) * v - 0.5 * dM * v * v) / M]

    def latch(t, y, u):
        return y[0] - g.phi_latch_rad

    latch.terminal, latch.direction = True, 1

    y, phi = [g.phi0_rad, 0.0], [g.phi0_rad]
    for k, u in enumerate(torque_nm):
        sol = solve_ivp(
            rhs,
            (k * g.control_dt_s, (k + 1) * g.control_dt_s),
            y,
            args=(max(u, 0.0),),
            method="DOP853",
            rtol=1e-10,
            atol=1e-12,
            events=latch,
        )
        if sol.status == 1:
            return np.array(phi), sol.t_events[0][0]
        y = sol.y[:, -1]
        phi.append(y[0])
    return np.array(phi), -1.0


def compare_until_first_latch(newton_run, phi_ref, t_latch_ref):
    """max |dphi| over the control instants before the first latch of either model."""
    first = min(t for t in (*newton_run["t_latch_s"], *np.atleast_1d(t_latch_ref)) if t >= 0.0)
    k = min(newton_run["phi_rad"].shape[1], np.shape(phi_ref)[-1])
    before = newton_run["t_s"][:k] < first
    return np.abs(newton_run["phi_rad"][:, :k][:, before] - np.asarray(phi_ref)[..., :k][..., before]).max()


@pytest.fixture(scope="module")
def symmetric():
    g, n = load_section(), 6
    torque = torque_schedule_nm(g)
    params, phi_kernel, t_latch_kernel = ring_kernel_run(g, n, torque, np.zeros(n))
    newton_run = simulate_ring_newton(g, n, torque, 0.0, phi_min_rad=params.phi_min_rad)
    return g, newton_run, (phi_kernel, t_latch_kernel), symmetric_ring_reference(g, n, torque, 0.0)


@pytest.fixture(scope="module")
def unequal_friction():
    # A second circular harmonic: the closure removes the first (a constant and a first harmonic
    # would keep all phi_k equal).
    g, n = load_section(), 5
    friction = 0.001 * (1.0 + 0.8 * np.cos(4 * np.pi * np.arange(n) / n))
    torque = torque_schedule_nm(g)
    params, phi_kernel, t_latch_kernel = ring_kernel_run(g, n, torque, friction)
    newton_run = simulate_ring_newton(g, n, torque, friction, phi_min_rad=params.phi_min_rad, stop_when="first")
    return g, newton_run, (phi_kernel, t_latch_kernel)


def test_symmetric_newton_ring_matches_closed_form(symmetric):
    g, nw, _, (phi_ref, t_latch_ref) = symmetric
    assert 0.0 < t_latch_ref < g.episode_s
    assert compare_until_first_latch(nw, phi_ref, t_latch_ref) < TOL_PHI_RAD
    np.testing.assert_allclose(nw["t_latch_s"], t_latch_ref, atol=g.control_dt_s)
    # All sections stay together (Steel's float32 solve only parts them slightly).
    before = nw["t_s"] < nw["t_latch_s"].min()
    assert np.ptp(nw["phi_rad"][:, before], axis=0).max() < 2.0e-3
    assert nw["centroid_drift_m"] < 5.0e-4  # floating: nothing pushes the ring


def test_symmetric_ring_kernel_matches_newton(symmetric):
    g, nw, (phi_kernel, t_latch_kernel), _ = symmetric
    assert np.all(t_latch_kernel > 0.0)
    assert compare_until_first_latch(nw, phi_kernel, t_latch_kernel) < TOL_PHI_RAD
    np.testing.assert_allclose(nw["t_latch_s"], t_latch_kernel, atol=g.control_dt_s)


def test_unequal_friction_ring_kernel_matches_newton(unequal_friction):
    g, nw, (phi_kernel, t_latch_kernel) = unequal_friction
    first_kernel = t_latch_kernel[t_latch_kernel > 0.0].min()
    # The sections part: the least damped latch first, seconds ahead of the others.
    assert np.ptp(phi_kernel[:, int(first_kernel / g.control_dt_s)]) > 1.0
    assert compare_until_first_latch(nw, phi_kernel, t_latch_kernel) < TOL_PHI_RAD
    first_newton = nw["t_latch_s"] >= 0.0
    np.testing.assert_array_equal(first_newton, np.isclose(t_latch_kernel, first_kernel))
    np.testing.assert_allclose(nw["t_latch_s"][first_newton], first_kernel, atol=g.control_dt_s)


def test_newton_ring_loops_stay_closed(symmetric, unequal_friction):
    assert symmetric[1]["closure_gap_m"] < 5.0e-5
    assert unequal_friction[1]["closure_gap_m"] < 5.0e-5


@pytest.mark.slow
@pytest.mark.parametrize(
    "motors, design",
    [(2, dict(capstan_mu=0.05)), (3, dict(capstan_mu=0.05, grading="capstan", design_capstan_mu=0.02))],
    ids=["two-motors-uniform", "three-motors-graded"],
)
def test_several_motors_with_capstan_loss_match_newton(motors, design):
    """N = 6, a cable per motor with its own tension schedule, capstan loss mu_p = 0.05 on
    uniform pulleys or on pulleys graded for 0.02: each hinge gets its own torque
    r_i exp(-mu_p beta i) T_m, the sections part by motor and along each cable, and the kernel
    (float64) follows Newton's multibody ring, driven hinge by hinge, up to the first latch."""
    g, n = load_section(), 6
    params = R.RingParams(sections=n, motors=motors, **design)
    t = g.control_dt_s * np.arange(g.episode_steps)
    tension = (g.u_max_nm / params.pulley_radius_m) * np.stack(
        [np.where(t < 0.5 + 0.2 * m, 1.0, 0.35 - 0.05 * m) for m in range(motors)], axis=1
    )
    torque = cable_torques_nm(params, tension)
    assert torque.shape == (n, 3, t.size) and np.ptp(torque[:, :, 0]) > 0.2 * torque.max()
    times = np.append(t, t[-1] + g.control_dt_s)
    run = R.ring_rollout(g, params, times, np.vstack([tension, tension[-1:]]), friction_nms=0.001)
    phi_kernel, t_latch_kernel = run["phi_rad"].T, np.nan_to_num(run["t_latch_s"], nan=-1.0)
    nw = simulate_ring_newton(g, n, torque, 0.001, phi_min_rad=params.phi_min_rad, stop_when="first")
    assert np.ptp(phi_kernel[:, g.episode_steps // 8]) > 0.05, "the design must part the sections"
    assert compare_until_first_latch(nw, phi_kernel, t_latch_kernel) < TOL_PHI_RAD
    first_kernel = t_latch_kernel[t_latch_kernel > 0.0].min()
    np.testing.assert_allclose(nw["t_latch_s"][nw["t_latch_s"] >= 0.0].min(), first_kernel, atol=g.control_dt_s)
