"""The Warp section kernel against an independent multibody model of the section in Newton.

Newton's model (kernels/newton_section.py) is eight rigid rods, a prismatic joint, revolute,
universal and ball joints and three loop closures, solved by SolverSteel; it shares nothing
with the reduced equation but the geometry. Both run the same varying torque schedule, which
latches inside the episode, at two frictions in one Newton model (one world each).
"""

import numpy as np
import pytest
import warp as wp

from kernels import section as S
from kernels.geometry import load_section
from kernels.newton_section import EARLY_LATCH_RAD, simulate_section_newton

FRICTIONS_NMS = (0.0, 0.001)
DT_NEWTON_S = 5.0e-4  # Steel is first order: its phi leads the reference by ~ dt/2 * phidot


def torque_schedule_nm(geometry):
    """Full torque, a near coast, a medium push, a coast, then a weak push (latches at 2.6 s and 7.4 s)."""
    t = geometry.control_dt_s * np.arange(geometry.episode_steps)
    fraction = np.select([t < 0.4, t < 1.5, t < 2.5, t < 4.0], [1.0, 0.05, 0.4, 0.0], 0.2)
    return geometry.u_max_nm * fraction


@pytest.fixture(scope="module")
def runs():
    g = load_section()
    torque = np.tile(torque_schedule_nm(g), (len(FRICTIONS_NMS), 1))
    newton_run = simulate_section_newton(g, torque, FRICTIONS_NMS, dt_s=DT_NEWTON_S)

    m = S.make_model(g, len(FRICTIONS_NMS), friction_nms=FRICTIONS_NMS, dtype=wp.float64)
    st, c = S.make_state(m), S.make_control(m)
    phi, phidot = [st.phi_rad.numpy().copy()], [st.phidot_rad_s.numpy().copy()]
    for k in range(torque.shape[1]):
        c.torque_nm.assign(torque[:, k])
        S.step(m, st, c)
        phi.append(st.phi_rad.numpy().copy())
        phidot.append(st.phidot_rad_s.numpy().copy())
    warp_run = dict(phi_rad=np.array(phi).T, phidot_rad_s=np.array(phidot).T, t_latch_s=st.t_latch_s.numpy())
    return g, newton_run, warp_run


def test_both_latch_inside_the_episode(runs):
    g, nw, wr = runs
    assert np.all((wr["t_latch_s"] > 0.0) & (wr["t_latch_s"] < g.episode_s))
    assert np.all((nw["t_latch_s"] > 0.0) & (nw["t_latch_s"] < g.episode_s))


def test_phi_agrees_until_latch(runs):
    g, nw, wr = runs
    for i in range(len(FRICTIONS_NMS)):
        before = nw["t_s"] < min(nw["t_latch_s"][i], wr["t_latch_s"][i])
        err = np.abs(nw["phi_rad"][i, before] - wr["phi_rad"][i, before])
        assert err.max() < 2.0e-3, f"c = {FRICTIONS_NMS[i]}: max |dphi| = {err.max():.2e} rad"


def test_latch_times_agree(runs):
    g, nw, wr = runs
    diff = np.abs(nw["t_latch_s"] - wr["t_latch_s"])
    assert np.all(diff < g.control_dt_s), f"latch time differences {diff} s"


def test_phidot_agrees_away_from_straight(runs):
    # Near straight the Vs nearly decouple and the multibody's hinge rate is not a reliable reading.
    g, nw, wr = runs
    for i in range(len(FRICTIONS_NMS)):
        away = (wr["phi_rad"][i] <= g.phi_latch_rad - EARLY_LATCH_RAD) & (nw["t_s"] < wr["t_latch_s"][i])
        np.testing.assert_allclose(nw["phidot_rad_s"][i, away], wr["phidot_rad_s"][i, away], rtol=1e-2, atol=5e-3)


def test_loops_stay_closed(runs):
    _, nw, _ = runs
    assert np.all(nw["closure_gap_m"] < 1.0e-5), nw["closure_gap_m"]
