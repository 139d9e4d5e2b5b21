"""The single-section simulator, against references that do not share its formulas.

The reference here rebuilds the section from its rod endpoint positions (docs/model.md section 1.3),
differentiates them numerically (complex step), forms the Lagrangian dynamics and integrates
them with scipy's solve_ivp to rtol 1e-11, one control step at a time.
"""

import math

import numpy as np
import pytest
import warp as wp
from scipy.integrate import solve_ivp

from kernels import section
from kernels.geometry import load_section

G = load_section()
A, B, H = G.horizontal_half_m, G.diagonal_half_m, G.height_m
FRICTIONS = (0.0, 0.0005, 0.001, 0.0015)


# --- independent reference ----------------------------------------------------------------
def rod_points(phi):
    """(rod mass, P, Q) of every moving rod, from the section's hinge positions (complex-safe)."""
    w = 2 * A * np.sin(phi / 2)
    a0, b0 = np.array([0, 0, 0]), np.array([0, 0, H])
    a1, b1 = np.array([w, 0, 0]), np.array([w, 0, H])
    ht = np.array([w / 2, -A * np.cos(phi / 2), H])
    hb = np.array([w / 2, -A * np.cos(phi / 2), 0])
    hd = np.array([w / 2, -np.sqrt(B**2 - (w**2 + H**2) / 4), H / 2])
    mh, md, mv = G.horizontal_half_mass_kg, G.diagonal_half_mass_kg, G.vertical_mass_kg
    return [(mv, a1, b1), (mh, b0, ht), (mh, ht, b1), (mh, a0, hb), (mh, hb, a1), (md, a0, hd), (md, hd, b1)]


def psi_of(phi):
    w = 2 * A * np.sin(phi / 2)
    return 2 * np.arcsin(np.sqrt(w**2 + H**2) / (2 * B))


def d_dphi(f, phi, eps=1e-20):
    """Complex-step derivative: exact to rounding, no cancellation."""
    return np.imag(f(phi + 1j * eps)) / eps


def inertia(phi):
    """M(phi) = sum m/3 (|vP|^2 + vP.vQ + |vQ|^2) per unit phidot."""
    m_total = 0.0
    for i in range(7):
        m = rod_points(phi)[i][0]
        vp = np.array([d_dphi(lambda x, j=j: rod_points(x)[i][1][j], phi) for j in range(3)])
        vq = np.array([d_dphi(lambda x, j=j: rod_points(x)[i][2][j], phi) for j in range(3)])
        m_total += m / 3 * (vp @ vp + vp @ vq + vq @ vq)
    return m_total


def reference_rhs(t, y, u, c):
    phi, phidot = y
    e = 1e-5  # M' by a fourth-order central difference of the complex-step M
    dm = (-inertia(phi + 2 * e) + 8 * inertia(phi + e) - 8 * inertia(phi - e) + inertia(phi - 2 * e)) / (12 * e)
    dpsi = d_dphi(psi_of, phi)
    q = u * (2 + dpsi) - c * (2 + dpsi**2) * phidot
    return [phidot, (q - 0.5 * dm * phidot**2) / inertia(phi)]


def reference_rollout(torque_per_step, c, phi0):
    """phi at every control step boundary, and (t_latch, phidot_latch) from a solve_ivp event."""
    dt = G.control_dt_s
    y = np.array([phi0, 0.0])
    phis, latch = [phi0], None
    for k, u in enumerate(torque_per_step):
        if latch is None:
            event = lambda t, y, *_: y[0] - math.pi  # noqa: E731
            event.terminal, event.direction = True, 1
            sol = solve_ivp(
                reference_rhs,
                (k * dt, (k + 1) * dt),
                y,
                args=(u, c),
                rtol=1e-11,
                atol=1e-13,
                events=event,
                method="DOP853",
            )
            if sol.t_events[0].size:
                latch = (sol.t_events[0][0], sol.y_events[0][0][1])
                y = np.array([math.pi, 0.0])
            else:
                y = sol.y[:, -1]
        phis.append(y[0])
    return np.array(phis), latch


def schedule(n_steps=300):
    """A varying torque that latches before 15 s at every friction of the test."""
    t = np.arange(n_steps) * G.control_dt_s
    return G.u_max_nm * np.clip(0.55 + 0.35 * np.sin(t / 1.3) - 0.04 * t, 0.02, 1.0)


def kernel_rollout(torque_per_step, c, phi0, dtype, num_envs=1):
    model = section.make_model(G, num_envs, c, dtype=dtype)
    state = section.make_state(model, phi0)
    control = section.make_control(model)
    phis = [state.phi_rad.numpy()[0]]
    for u in torque_per_step:
        control.torque_nm.fill_(float(u))
        section.step(model, state, control)
        phis.append(state.phi_rad.numpy()[0])
    latch = (state.t_latch_s.numpy()[0], state.phidot_latch_rad_s.numpy()[0]) if state.latched.numpy()[0] else None
    return np.array(phis, dtype=np.float64), latch


@pytest.fixture(scope="module")
def references():
    torque = schedule()
    return torque, {c: reference_rollout(torque, c, G.phi0_rad) for c in FRICTIONS}


# --- the specification --------------------------------------------------------------------
def test_inertia_matches_model_sanity_figures():
    model = section.make_model(G, 1, 0.0, dtype=wp.float64)
    m = section.inertia_terms(model, [0.2, 1.5, math.pi])[:, 0]
    np.testing.assert_allclose(m, [2.88e-3, 1.72e-3, 2.24e-4], rtol=3e-3)
    phis = np.linspace(0.1, math.pi, 17)
    terms = section.inertia_terms(model, phis)
    np.testing.assert_allclose(terms[:, 0], [inertia(p) for p in phis], rtol=1e-12)
    np.testing.assert_allclose(terms[:, 2], [d_dphi(psi_of, p) for p in phis], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dtype,tol_rad", [(wp.float32, 1e-4), (wp.float64, 2e-6)])
@pytest.mark.parametrize("c", FRICTIONS)
def test_phi_matches_solve_ivp_over_15_s(references, c, dtype, tol_rad):
    torque, refs = references
    ref_phi, ref_latch = refs[c]
    phi, latch = kernel_rollout(torque, c, G.phi0_rad, dtype)
    assert ref_latch is not None and latch is not None, "the schedule must latch at every friction"
    assert np.max(np.abs(phi - ref_phi)) < tol_rad
    # the latch is placed inside the substep: time and velocity far finer than a control step
    assert abs(latch[0] - ref_latch[0]) < (2e-4 if dtype == wp.float32 else 1e-6)
    assert abs(latch[1] - ref_latch[1]) < (1e-3 if dtype == wp.float32 else 1e-5) * max(1.0, ref_latch[1])


def test_latch_is_plastic_whatever_the_torque():
    model = section.make_model(G, 1, 0.001)
    state, control = section.make_state(model), section.make_control(model)
    control.torque_nm.fill_(G.u_max_nm)
    for _ in range(60):
        section.step(model, state, control)
    assert state.latched.numpy()[0] == 1
    assert state.phi_rad.numpy()[0] == np.float32(math.pi) and state.phidot_rad_s.numpy()[0] == 0.0
    t_latch = state.t_latch_s.numpy()[0]
    assert 1.5 < t_latch < 2.5  # the paper's figure: full torque latches after about 2.1 s at 3.4 rad/s
    assert 3.0 < state.phidot_latch_rad_s.numpy()[0] < 3.8
    for _ in range(20):  # a latched hinge stays put
        section.step(model, state, control)
    assert state.phi_rad.numpy()[0] == np.float32(math.pi) and state.t_latch_s.numpy()[0] == t_latch


def test_negative_torque_acts_as_zero():
    """The command interface can only pull: a negative request is no torque at all."""
    model = section.make_model(G, 2, 0.001)
    state, control = section.make_state(model, 1.0), section.make_control(model)
    control.torque_nm.assign(np.array([-1e-3, 0.0], dtype=np.float32))
    for _ in range(20):
        section.step(model, state, control)
    phi = state.phi_rad.numpy()
    assert phi[0] == phi[1] == np.float32(1.0)


@pytest.mark.parametrize("dtype,rtol", [(wp.float32, 1e-4), (wp.float64, 1e-7)])
def test_kinetic_energy_equals_torque_work_without_friction(dtype, rtol):
    """c = 0: T(t) - T(0) = sum_k u_k (2 dphi + dpsi) (virtual work of the three hinge torques)."""
    torque = schedule(200)
    model = section.make_model(G, 1, 0.0, dtype=dtype)
    state, control = section.make_state(model), section.make_control(model)
    phi_prev, phidot_prev, work = G.phi0_rad, 0.0, 0.0
    for u in torque:
        control.torque_nm.fill_(float(u))
        section.step(model, state, control)
        if state.latched.numpy()[0]:
            break
        phi = float(state.phi_rad.numpy()[0])
        # u as the kernel saw it (float32 rounding of the command counts at this tolerance)
        u_eff = float(np.asarray(u, dtype=wp.dtype_to_numpy(dtype)))
        work += u_eff * (2 * (phi - phi_prev) + psi_of(phi) - psi_of(phi_prev))
        phi_prev, phidot_prev = phi, float(state.phidot_rad_s.numpy()[0])
    assert phi_prev > 2.5, "the check must cover most of the deployment"
    kinetic = 0.5 * inertia(phi_prev) * phidot_prev**2
    assert abs(kinetic - work) <= rtol * work


def test_batch_env_equals_single_env_run():
    """Env i of a batch of 4096 with mixed frictions, initial angles and torques is env i alone."""
    rng = np.random.default_rng(7)
    n, steps = 4096, 300
    friction = rng.uniform(0.0, 0.002, n)
    phi0 = rng.uniform(math.radians(5), math.radians(60), n)
    torque = rng.uniform(0.0, 0.2 * G.u_max_nm, (steps, n)).astype(np.float32)
    model = section.make_model(G, n, friction)
    state, control = section.make_state(model, phi0), section.make_control(model)
    for k in range(steps):
        control.torque_nm.assign(torque[k])
        section.step(model, state, control)
    assert 0 < state.latched.numpy().sum() < n  # both outcomes occur in the batch
    for i in (0, 1, 777, 2048, n - 1):
        single = section.make_model(G, 1, friction[i])
        s_state, s_control = section.make_state(single, phi0[i]), section.make_control(single)
        for k in range(steps):
            s_control.torque_nm.fill_(float(torque[k, i]))
            section.step(single, s_state, s_control)
        for name in ("phi_rad", "phidot_rad_s", "latched", "t_latch_s", "phidot_latch_rad_s"):
            assert getattr(s_state, name).numpy()[0] == getattr(state, name).numpy()[i], name


def test_step_replays_from_a_captured_graph():
    """One control step records into a graph (CUDA graph on cuda) and replays to the same state."""
    model = section.make_model(G, 64, np.linspace(0, 0.0015, 64))
    direct, captured = section.make_state(model), section.make_state(model)
    control = section.make_control(model)
    control.torque_nm.fill_(0.8 * G.u_max_nm)
    with wp.ScopedCapture(device=model.device) as capture:
        section.step(model, captured, control)
    for _ in range(100):
        section.step(model, direct, control)
        wp.capture_launch(capture.graph)
    for a, b in zip(direct.arrays(), captured.arrays()):
        np.testing.assert_array_equal(a.numpy(), b.numpy())


def test_state_is_shared_with_torch_without_copy():
    torch = pytest.importorskip("torch")
    model = section.make_model(G, 8, 0.001)
    state = section.make_state(model)
    view = wp.to_torch(state.phi_rad)
    view[3] = 1.25
    assert state.phi_rad.numpy()[3] == np.float32(1.25)
    assert isinstance(view, torch.Tensor)


@pytest.mark.parametrize("bad", [-1e-4, float("nan"), float("inf")])
def test_bad_friction_is_refused(bad):
    with pytest.raises(ValueError, match="friction_nms"):
        section.make_model(G, 4, [0.001, bad, 0.0, 0.0])


@pytest.mark.parametrize("deg", [0.0, 180.0, -5.0, 200.0, float("nan")])
def test_bad_initial_angle_is_refused(deg):
    model = section.make_model(G, 1, 0.001)
    with pytest.raises(ValueError, match="phi0"):
        section.make_state(model, math.radians(deg))


# --- where the integrator's input bounds come from (docs/integrator-bounds.md) -----------------
def test_the_torque_bound_is_where_rk4_still_matches_solve_ivp():
    """At MAX_TORQUE_U_MAX u_max from rest (the one RK4 step that is not split) the latch is within
    2e-5 s and 2e-4 of solve_ivp's; ten times that is milliseconds off (why the bound is there)."""
    for factor, close in ((section.MAX_TORQUE_U_MAX, True), (10 * section.MAX_TORQUE_U_MAX, False)):
        torque = np.full(20, factor * G.u_max_nm)
        _, ref = reference_rollout(torque, 0.001, G.phi0_rad)
        _, got = kernel_rollout(torque, 0.001, G.phi0_rad, wp.float64)
        dt, dv = abs(got[0] - ref[0]), abs(got[1] - ref[1]) / ref[1]
        assert (dt < 2e-5 and dv < 2e-4) == close, (factor, dt, dv)
    assert section.max_torque_nm(G) == pytest.approx(0.2)


def coast_near_straight(friction_nms):
    """|phidot| over 3 s of a hinge let go at 0.01 rad short of straight, 1 mrad/s, no torque."""
    model = section.make_model(G, 1, 0.0, dtype=wp.float64)
    model.friction_nms.fill_(friction_nms)  # past make_model's check, to see what the bound keeps out
    state, control = section.make_state(model, math.pi - 0.01), section.make_control(model)
    state.phidot_rad_s.fill_(1e-3)
    speeds = []
    for _ in range(60):
        section.step(model, state, control)
        speeds.append(abs(state.phidot_rad_s.numpy()[0]))
    return np.array(speeds)


def test_the_friction_bound_is_where_the_hinge_rk4_step_is_stable():
    limit = section.max_friction_nms(G)
    assert 0.005 < limit < 0.0062  # RK4's 2.785 on the fastest friction rate (near straight), 90 %
    assert np.all(np.diff(coast_near_straight(limit)) <= 0), "friction only slows a coasting hinge"
    assert coast_near_straight(1.3 * limit).max() > 1e-3, "past the bound the step amplifies it"
    assert section.max_friction_nms(G, substeps=4) == pytest.approx(4 * limit)
    with pytest.raises(ValueError, match=r"friction_nms must be <= 0.0056"):
        section.make_model(G, 1, 1e308)


def test_section_file_substeps_have_an_upper_bound(tmp_path):
    """More substeps only cost time past 64 (kernels/bounds.py): 10^5 made one rollout run minutes,
    silently. The file is named with its key."""
    from kernels.configfile import ConfigError
    from kernels.geometry import SECTION_FILE

    bad = tmp_path / "section.toml"
    bad.write_text(SECTION_FILE.read_text().replace("substeps = 1 ", "substeps = 100000 "))
    with pytest.raises(ConfigError) as err:
        load_section(bad)
    assert str(err.value) == f"{bad}: motion.substeps must be <= 64, got 100000"
    bad.write_text(SECTION_FILE.read_text().replace("substeps = 1 ", "substeps = 64 "))
    assert load_section(bad).substeps == 64
