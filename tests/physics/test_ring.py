"""The ring truss simulator (docs/model.md section 2), against references that do not share its formulas.

- The symmetric ring: a regular polygon of N sections at one fold angle, rebuilt here from its
  rod endpoint positions, differentiated by complex step, a one-degree-of-freedom Lagrangian
  integrated with scipy's solve_ivp (rtol 1e-11) one control step at a time.
- Kinetic energy and momentum: from `ring_rod_endpoints` (every rod's endpoints), differentiated
  along the state's velocity by central differences, T = sum m/6 (|vP|^2 + vP.vQ + |vQ|^2).
- Hinge and motor work: the tension is constant within a control step, so the work of a hinge
  torque is exactly (r_p * tension at the pulley) * (its angle's increment), and the motor's is
  T * r_p * (the cable's whole angle increment).
- Closure: the polygon of `ring_vertices` (numpy) must end where it starts.

Tolerances are float64 unless a test says otherwise; float32 is checked against float64.
"""

import dataclasses
import functools
import json
import math
import re

import numpy as np
import pytest
import warp as wp
from scipy.integrate import solve_ivp

from kernels import ring
from kernels.configfile import ConfigError
from kernels.geometry import load_section

G = load_section()
A, B, H = G.horizontal_half_m, G.diagonal_half_m, G.height_m
MH, MD, MV = G.horizontal_half_mass_kg, G.diagonal_half_mass_kg, G.vertical_mass_kg
DT = G.control_dt_s
RING = ring.load_ring()


def params(**kw):
    return dataclasses.replace(RING, **kw)


def psi_of(phi):
    w = 2 * A * np.sin(phi / 2)
    return 2 * np.arcsin(np.sqrt(w**2 + H**2) / (2 * B))


# --- independent reference: the symmetric ring -------------------------------------------
def symmetric_rods(phi, n):
    """(mass, P, Q) of every rod of the regular ring centred on the axis (complex-safe)."""
    w = 2 * A * np.sin(phi / 2)
    circum = w / (2 * math.sin(math.pi / n))
    apothem = circum * math.cos(math.pi / n)
    k = np.arange(n)
    corner = -math.pi / 2 - math.pi / n + 2 * math.pi * k / n  # vertical k
    middle = corner + math.pi / n  # section k's radial plane
    vx, vy = circum * np.cos(corner), circum * np.sin(corner)
    vx1, vy1 = np.roll(vx, -1), np.roll(vy, -1)
    r_hinge = apothem + A * np.cos(phi / 2)  # V hinges fold outward
    r_diag = apothem + np.sqrt(B**2 - (w**2 + H**2) / 4)

    def point(x, y, z):
        return np.stack([x, y, np.full_like(x, z)], -1)

    a0, b0, a1, b1 = point(vx, vy, 0), point(vx, vy, H), point(vx1, vy1, 0), point(vx1, vy1, H)
    ht = point(r_hinge * np.cos(middle), r_hinge * np.sin(middle), H)
    hb = point(r_hinge * np.cos(middle), r_hinge * np.sin(middle), 0)
    hd = point(r_diag * np.cos(middle), r_diag * np.sin(middle), H / 2)
    return [(MV, a0, b0), (MH, b0, ht), (MH, ht, b1), (MH, a0, hb), (MH, hb, a1), (MD, a0, hd), (MD, hd, b1)]


def symmetric_inertia(phi, n, eps=1e-20):
    """M(phi) = sum m/3 (|vP|^2 + vP.vQ + |vQ|^2) per unit phidot, every vertical once."""
    total = 0.0
    for m, p, q in symmetric_rods(phi + 1j * eps, n):
        vp, vq = np.imag(p) / eps, np.imag(q) / eps
        total += m / 3 * np.sum(vp * vp + vp * vq + vq * vq)
    return total


def symmetric_rhs(t, y, n, tension, friction):
    phi, phidot = y
    e = 1e-5
    dm = (
        -symmetric_inertia(phi + 2 * e, n)
        + 8 * symmetric_inertia(phi + e, n)
        - 8 * symmetric_inertia(phi - e, n)
        + symmetric_inertia(phi - 2 * e, n)
    ) / (12 * e)
    dpsi = np.imag(psi_of(phi + 1e-20j)) / 1e-20
    q = n * (tension * RING.pulley_radius_m * (2 + dpsi) - friction * (2 + dpsi**2) * phidot)
    return [phidot, (q - 0.5 * dm * phidot**2) / symmetric_inertia(phi, n)]


def symmetric_reference(tension_per_step, n, friction):
    """phi at every control step boundary and (t_latch, phidot_latch) of the symmetric ring."""
    y, phis, latch = np.array([G.phi0_rad, 0.0]), [G.phi0_rad], None
    for k, tension in enumerate(tension_per_step):
        if latch is None:
            event = lambda t, y, *_: y[0] - math.pi  # noqa: E731
            event.terminal, event.direction = True, 1
            sol = solve_ivp(
                symmetric_rhs,
                (k * DT, (k + 1) * DT),
                y,
                args=(n, tension, friction),
                rtol=1e-11,
                atol=1e-13,
                method="DOP853",
                events=event,
            )
            if sol.t_events[0].size:
                latch = (sol.t_events[0][0], sol.y_events[0][0][1])
                y = np.array([math.pi, 0.0])
            else:
                y = sol.y[:, -1]
        phis.append(y[0])
    return np.array(phis), latch


# --- independent reference: energy and momentum from the rod endpoints -----------------------
def endpoint_velocities(p, phi, phidot, base, base_vel, eps=1e-6):
    x = lambda s: ring.ring_rod_endpoints(G, p, phi + s * phidot, base + s * base_vel)  # noqa: E731
    return x(0.0), (x(eps) - x(-eps)) / (2 * eps)


def kinetic_energy(p, phi, phidot, base, base_vel):
    _, v = endpoint_velocities(p, phi, phidot, base, base_vel)
    vp, vq = v[:, 0], v[:, 1]
    m = ring.ring_rod_masses(G, p)
    return float(np.sum(m / 6 * np.sum(vp * vp + vp * vq + vq * vq, axis=-1)))


def linear_momentum(p, phi, phidot, base, base_vel):
    _, v = endpoint_velocities(p, phi, phidot, base, base_vel)
    return np.sum(ring.ring_rod_masses(G, p)[:, None] * 0.5 * (v[:, 0] + v[:, 1]), axis=0)[:2]


def closure_gap_m(p, phi):
    verts = ring.ring_vertices(G, p, phi, np.zeros(2))
    return np.linalg.norm(verts[..., -1, :] - verts[..., 0, :], axis=-1)


# --- the simulator, one ring per run, every control step recorded ---------------------------
def rollout(p, commands, friction=0.001, dtype=wp.float64, phi0=None):
    """commands: (steps, motors) motor commands in [0, 1]. Returns per-step records and the state."""
    model = ring.make_ring_model(G, p, 1, friction, dtype=dtype)
    state, control = ring.make_ring_state(model, phi0), ring.make_ring_control(model)
    keys = ("phi_rad", "phidot_rad_s", "hinge_mode", "tension_n", "base_pos_m", "base_vel_m_s")
    rec = {k: [getattr(state, k).numpy()[0].copy()] for k in keys}
    for k in ("motor_work_j", "hinge_work_j", "friction_loss_j", "impact_loss_j"):
        rec[k] = [0.0]
    for cmd in np.asarray(commands, dtype=np.float64).reshape(len(commands), -1):
        control.tension_n.assign(ring.tension_from_command(cmd, p.tension_max_n, dtype).reshape(1, -1))
        ring.ring_step(model, state, control)
        for k in keys:
            rec[k].append(getattr(state, k).numpy()[0].copy())
        for k in ("motor_work_j", "hinge_work_j", "friction_loss_j", "impact_loss_j"):
            rec[k].append(float(getattr(state, k).numpy()[0]))
    out = {k: np.asarray(v, dtype=np.float64) for k, v in rec.items()}
    out["hinge_mode"] = out["hinge_mode"].astype(int)
    out["tension_n"] = out["tension_n"][1:]  # the tension in force during each step
    out["t_latch_s"] = state.t_latch_s.numpy()[0].astype(np.float64)
    out["phidot_latch_rad_s"] = state.phidot_latch_rad_s.numpy()[0].astype(np.float64)
    out["latch_group"] = state.latch_group.numpy()[0]
    out["model"], out["state"], out["control"] = model, state, control
    return out


def varying(n_steps, level, period_s=1.3):
    """A smoothly varying command around `level`."""
    t = np.arange(n_steps) * DT
    return np.clip(level * (1.0 + 0.4 * np.sin(t / period_s)), 0.0, 1.0)[:, None]


# --- the specification --------------------------------------------------------------------------
def test_ring_file_holds_the_model_defaults():
    assert (RING.sections, RING.support, RING.motor_layout) == (24, "floating", "one")
    assert RING.pulley_radius_m == 0.01 and RING.wrap_angle_rad == pytest.approx(math.pi / 2)
    assert RING.capstan_mu == 0.01 and RING.tension_max_n == 5.0
    assert RING.phi_min_rad == pytest.approx(math.radians(5.0))
    # deployed, 24 sections make a ring of 2a / (2 sin(pi/N)) = 2.21 m radius
    verts = ring.ring_vertices(G, RING, np.full(24, math.pi), np.zeros(2))
    centre = verts[:-1].mean(axis=0)
    assert np.linalg.norm(verts[:-1] - centre, axis=1) == pytest.approx(2.21, abs=0.005)
    # 72 pulleys leave 32% of the motor's tension at the far end
    motor, factor = ring.cable_layout(RING)
    far_end = factor[-1, -1] * math.exp(-RING.capstan_mu * RING.wrap_angle_rad)
    assert np.all(motor == 0) and far_end == pytest.approx(0.32, abs=0.005)


def test_rod_endpoints_form_the_closed_ring_with_outward_hinges():
    p = params(sections=8)
    phi = np.full(8, 1.2)
    rods = ring.ring_rod_endpoints(G, p, phi, ring.regular_base_m(G, p, 1.2))
    assert rods.shape == (8 * 7, 2, 3)
    lengths = np.linalg.norm(rods[:, 1] - rods[:, 0], axis=-1).reshape(8, 7)
    np.testing.assert_allclose(lengths, np.tile([H, A, A, A, A, B, B], (8, 1)), rtol=1e-12)
    per = rods.reshape(8, 7, 2, 3)
    # the verticals are shared: section k's right end is section k+1's vertical, the last one's is vertical 0
    np.testing.assert_allclose(per[:, 2, 1], np.roll(per[:, 0, 1], -1, axis=0), atol=1e-12)
    # the regular ring is centred on the axis; the V hinges fold outward, away from it
    radial = lambda pt: np.linalg.norm(pt[..., :2], axis=-1)  # noqa: E731
    chord_mid = 0.5 * (per[:, 0, 0] + np.roll(per[:, 0, 0], -1, axis=0))
    assert np.all(radial(per[:, 1, 1]) > radial(chord_mid) + 0.1)
    # the diagonal of section k runs from vertical k at z = 0 to vertical k+1 at z = h
    np.testing.assert_allclose(per[:, 5, 0], per[:, 0, 0], atol=1e-12)
    np.testing.assert_allclose(per[:, 6, 1], np.roll(per[:, 0, 1], -1, axis=0), atol=1e-12)
    assert ring.ring_rod_masses(G, p).sum() == pytest.approx(8 * (MV + 4 * MH + 2 * MD))
    # T = 1/2 M phidot^2 of the symmetric ring, from these endpoints and from the reference's
    for x in (0.3, 1.5):
        base_rate = (ring.regular_base_m(G, p, x + 1e-7) - ring.regular_base_m(G, p, x - 1e-7)) / 2e-7
        kinetic = kinetic_energy(p, np.full(8, x), np.ones(8), ring.regular_base_m(G, p, x), base_rate)
        assert 2 * kinetic == pytest.approx(symmetric_inertia(x, 8), rel=1e-7)


@pytest.mark.parametrize("n", [6, 24])
def test_floating_symmetric_ring_is_the_one_dof_ring(n):
    """No capstan loss, equal friction: every section keeps one angle, that of the symmetric
    one-degree-of-freedom ring, up to the latch of all of them at once."""
    p = params(sections=n, capstan_mu=0.0)
    steps = 32 if n == 6 else 60
    command = varying(steps, 0.1 if n == 6 else 0.5)
    run = rollout(p, command, friction=0.001)
    ref_phi, ref_latch = symmetric_reference(command[:, 0] * p.tension_max_n, n, 0.001)
    assert ref_latch is not None, "the schedule must latch"
    assert np.max(np.ptp(run["phi_rad"], axis=1)) < 1e-6
    assert np.max(np.ptp(run["phidot_rad_s"], axis=1)) < 1e-6
    assert np.max(np.abs(run["phi_rad"][:, 0] - ref_phi)) < 1e-5
    assert np.all(run["hinge_mode"][-1] == ring.MODE_LATCHED)
    np.testing.assert_allclose(run["t_latch_s"], ref_latch[0], atol=1e-5)
    np.testing.assert_allclose(run["phidot_latch_rad_s"], ref_latch[1], rtol=1e-4)
    # free floating and symmetric, the ring grows about its centre, which stays on the axis
    free = run["hinge_mode"][:, 0] == ring.MODE_FREE
    base_ref = ring.regular_base_m(G, p, run["phi_rad"][free, 0])
    np.testing.assert_allclose(run["base_pos_m"][free], base_ref, atol=1e-7)


def test_clamped_ring_keeps_its_mirror_symmetry_and_opens_next_to_the_clamp():
    """Clamped at vertical 0, the ring grows away from the clamp: sections 0 and N-1 open first
    (and push their neighbours onto the fold stop); phi_k = phi_{N-1-k} throughout, through
    stops and latches."""
    p = params(sections=8, support="clamped", capstan_mu=0.0)
    run = rollout(p, np.full((40, 1), 0.3))
    phi = run["phi_rad"]
    assert np.max(np.abs(phi - phi[:, ::-1])) < 1e-9
    np.testing.assert_allclose(run["t_latch_s"], run["t_latch_s"][::-1], atol=1e-9)
    early = phi[6]  # t = 0.3 s
    assert early[0] >= early.max() - 1e-12 and early[0] - np.sort(early)[-3] > 0.03
    first = np.argsort(run["t_latch_s"])[:2]
    assert set(first.tolist()) == {0, 7}
    assert np.any(run["hinge_mode"] == ring.MODE_STOPPED), "the sections beside them fold to the stop"
    assert phi.min() >= p.phi_min_rad - 1e-12
    assert np.all(run["base_pos_m"] == run["base_pos_m"][0]) and np.all(run["base_vel_m_s"] == 0.0)


def test_closure_drift_stays_under_1e_6_m_over_15_s():
    """24 sections, capstan loss, random per-hinge friction, 300 steps of a varying command."""
    rng = np.random.default_rng(3)
    friction = rng.uniform(0.0005, 0.0015, (1, 24, 3))
    run = rollout(RING, varying(300, 0.02, period_s=2.0), friction=friction)
    assert np.any(run["hinge_mode"][-1] == ring.MODE_FREE), "the check must cover a moving ring"
    assert np.max(closure_gap_m(RING, run["phi_rad"])) < 1e-6


def test_energy_balance_before_latching():
    """Kinetic energy change = hinge torque work - friction loss (1e-4 relative); the motor's
    work exceeds the hinges' by the capstan loss, and equals it without capstan friction."""
    rng = np.random.default_rng(5)
    friction = rng.uniform(0.0005, 0.0015, (1, 8, 3))
    for mu in (0.01, 0.0):
        p = params(sections=8, capstan_mu=mu)
        run = rollout(p, varying(40, 0.04), friction=friction)
        free = np.all(run["hinge_mode"] == ring.MODE_FREE, axis=1)
        end = int(np.argmin(free)) - 1 if not free.all() else len(free) - 1
        assert end > 20, "the check must cover most of the deployment"
        phi, phidot = run["phi_rad"], run["phidot_rad_s"]
        kinetic = [
            kinetic_energy(p, phi[s], phidot[s], run["base_pos_m"][s], run["base_vel_m_s"][s]) for s in range(end + 1)
        ]
        # exact works of the step-wise constant tension: r_p T_pulley * (angle increment)
        motor, factor = ring.cable_layout(p)
        t_motor = run["tension_n"][:end, 0]  # (steps,): one motor, tension at section 0 = motor's
        dphi = np.diff(phi[: end + 1], axis=0)
        dpsi = np.diff(psi_of(phi[: end + 1]), axis=0)
        r_p = p.pulley_radius_m
        pulleys = factor[:, 0] * dphi + factor[:, 1] * dpsi + factor[:, 2] * dphi  # top, diagonal, bottom
        hinge = np.cumsum(t_motor * r_p * np.sum(pulleys, axis=1))
        motor_work = np.cumsum(t_motor * r_p * np.sum(2 * dphi + dpsi, axis=1))
        # the kernel integrates the works with RK4 along the motion (one step per control period)
        np.testing.assert_allclose(run["hinge_work_j"][1 : end + 1], hinge, rtol=1e-6)
        np.testing.assert_allclose(run["motor_work_j"][1 : end + 1], motor_work, rtol=1e-6)
        balance = np.asarray(kinetic[1:]) - kinetic[0] - (hinge - run["friction_loss_j"][1 : end + 1])
        assert np.max(np.abs(balance)) < 1e-4 * hinge[-1]
        capstan = motor_work - hinge
        if mu > 0:
            assert np.all(capstan[5:] > 0.01 * hinge[5:])
        else:
            np.testing.assert_allclose(capstan, 0.0, atol=1e-12)
        # the friction loss is sum c (2 + psi'^2) phidot^2 integrated (trapezoid: a coarse check)
        dpsi_dphi = np.imag(psi_of(phi[: end + 1] + 1e-20j)) / 1e-20
        c_h = friction[0, :, 0] + friction[0, :, 2]
        power = np.sum((c_h + friction[0, :, 1] * dpsi_dphi**2) * phidot[: end + 1] ** 2, axis=1)
        loss = np.sum(0.5 * (power[1:] + power[:-1])) * DT
        assert run["friction_loss_j"][end] == pytest.approx(loss, rel=2e-2)


def test_capstan_loss_shapes_the_deployment_and_the_fold_stop_holds():
    """mu_p = 0.01: tension falls by exp(-mu_p beta) at every pulley; the sections near the motor
    open first, the closure pushes others onto the fold stop, the ring stays closed."""
    run = rollout(RING, np.full((90, 1), 0.3))
    p = RING
    decay = math.exp(-p.capstan_mu * p.wrap_angle_rad)
    np.testing.assert_allclose(run["tension_n"][0], 0.3 * p.tension_max_n * decay ** (3 * np.arange(24)), rtol=1e-12)
    phi = run["phi_rad"]
    assert np.max(np.ptp(phi, axis=1)) > 1.0  # sections deploy differently
    assert phi[10, 0] > phi[10, 12]
    assert np.any(run["hinge_mode"] == ring.MODE_STOPPED)
    assert phi.min() >= p.phi_min_rad - 1e-12  # no section through the stop
    assert np.max(closure_gap_m(p, phi)) < 1e-6
    assert np.all(run["hinge_mode"][-1] == ring.MODE_LATCHED)


def test_two_motors_each_drive_their_half():
    p = params(sections=8, motor_layout="two")
    run = rollout(p, np.tile([0.2, 0.1], (2, 1)))
    decay = math.exp(-p.capstan_mu * p.wrap_angle_rad)
    expected = np.concatenate([0.2 * decay ** (3 * np.arange(4)), 0.1 * decay ** (3 * np.arange(4))])
    np.testing.assert_allclose(run["tension_n"][0], expected * p.tension_max_n, rtol=1e-12)


def test_group_latch_near_full_deployment():
    """When the sections still free lie in a closed half-plane of directions, the closure holds
    them straight: they latch as one group (one time, one velocity); nothing blows up."""
    p = params(sections=8, capstan_mu=0.05)
    run = rollout(p, np.full((40, 1), 0.3))
    assert np.all(run["hinge_mode"][-1] == ring.MODE_LATCHED)
    groups = run["latch_group"]
    leaders, counts = np.unique(groups, return_counts=True)
    assert np.any(counts > 1), "this schedule ends in a group latch"
    for g in leaders[counts > 1]:
        members = np.flatnonzero(groups == g)
        assert np.all(run["t_latch_s"][members] == run["t_latch_s"][g])
        assert np.all(run["phidot_latch_rad_s"][members] == run["phidot_latch_rad_s"][g])
    assert np.all(np.isfinite(run["phidot_rad_s"])) and np.max(np.abs(run["phidot_rad_s"])) < 50
    assert np.max(closure_gap_m(p, run["phi_rad"])) < 1e-6
    assert run["phi_rad"].min() >= p.phi_min_rad - 1e-12
    # every plastic latch dissipates; the floating ring keeps zero momentum through them all
    assert np.all(np.diff(run["impact_loss_j"]) >= -1e-9)
    for s in range(0, 41, 5):
        mom = linear_momentum(
            p, run["phi_rad"][s], run["phidot_rad_s"][s], run["base_pos_m"][s], run["base_vel_m_s"][s]
        )
        assert np.linalg.norm(mom) < 5e-7  # RK4 error; the rods carry sum m abs(v) up to 0.35 kg m/s


@pytest.mark.parametrize("dtype", [wp.float64, wp.float32])
def test_no_multiplier_blow_up_at_full_deployment(dtype):
    """Every section a hair from straight, velocities off symmetry by rounding: the closure force
    and the accelerations stay at their physical size (the closure rows are scaled and a row
    carried only by straight sections is dropped, not inverted)."""
    p = params(sections=6, capstan_mu=0.0)
    model = ring.make_ring_model(G, p, 1, 0.001, dtype=dtype)
    state, control = ring.make_ring_state(model), ring.make_ring_control(model)
    control.tension_n.fill_(float(ring.tension_from_command(0.1, p.tension_max_n, dtype)))
    rng = np.random.default_rng(0)
    np_dtype = wp.dtype_to_numpy(dtype)
    for gap in 10.0 ** -np.arange(1, 11):
        state.phi_rad.assign(np.full((1, 6), math.pi - gap, dtype=np_dtype))
        noise = 1e-13 if dtype == wp.float64 else 1e-6  # a few rounding units of 7 rad/s
        state.phidot_rad_s.assign((7.0 + noise * rng.standard_normal((1, 6))).astype(np_dtype))
        d = ring.ring_diagnostics(model, state, control)
        assert math.hypot(d["closure_force_x_n"][0], d["closure_force_y_n"][0]) < 5.0
        acc = d["phiddot_rad_s2"][0]
        assert np.all(np.abs(acc) < 200) and np.ptp(acc) < 1.0


def test_float32_tracks_float64():
    command = varying(60, 0.3)
    r64 = rollout(RING, command, dtype=wp.float64)
    r32 = rollout(RING, command, dtype=wp.float32)
    free = np.all((r64["hinge_mode"] != ring.MODE_LATCHED) & (r32["hinge_mode"] != ring.MODE_LATCHED), axis=1)
    assert free.sum() > 20
    assert np.max(np.abs(r32["phi_rad"][free] - r64["phi_rad"][free])) < 1e-3
    assert np.max(closure_gap_m(RING, r32["phi_rad"])) < 2e-5


def test_batch_and_reset():
    """Ring i of a batch is ring i alone; a masked reset puts back only the masked rings."""
    p = params(sections=6)
    rng = np.random.default_rng(1)
    friction = rng.uniform(0.0005, 0.0015, (3, 6, 3))
    commands = np.array([[0.05], [0.1], [0.0]])
    model = ring.make_ring_model(G, p, 3, friction, dtype=wp.float64)
    state, control = ring.make_ring_state(model, [0.2, 0.3, 0.4]), ring.make_ring_control(model)
    control.tension_n.assign(ring.tension_from_command(commands, p.tension_max_n))
    for _ in range(10):
        ring.ring_step(model, state, control)
    for i in range(3):
        alone = rollout(p, np.tile(commands[i], (10, 1)), friction=friction[i : i + 1], phi0=[0.2, 0.3, 0.4][i])
        np.testing.assert_array_equal(state.phi_rad.numpy()[i], alone["phi_rad"][-1])
    before = state.phi_rad.numpy().copy()
    mask = wp.array([0, 1, 0], dtype=wp.int32)
    ring.ring_reset(model, state, mask, wp.array(np.full((3, 1), 0.5), dtype=wp.float64))
    after = state.phi_rad.numpy()
    np.testing.assert_array_equal(after[[0, 2]], before[[0, 2]])
    np.testing.assert_allclose(after[1], 0.5, atol=1e-15)
    assert state.phidot_rad_s.numpy()[1].max() == 0.0 and state.step_count.numpy().tolist() == [10, 0, 10]
    # unequal initial angles are moved to the nearest closed ring
    uneven = np.array([[0.3, 0.5, 0.4, 0.6, 0.35, 0.45]] * 3)
    ring.ring_reset(model, state, wp.ones(3, dtype=wp.int32), wp.array(uneven, dtype=wp.float64))
    phi = state.phi_rad.numpy()
    assert np.max(closure_gap_m(p, phi)) < 1e-12 and np.max(np.abs(phi - uneven)) < 0.2


def test_bad_input_is_refused_with_the_value_named():
    with pytest.raises(ValueError, match="sections must be an integer >= 3, got 2"):
        params(sections=2)
    with pytest.raises(ValueError, match="motor_layout must be one of one, two, got 'three'"):
        params(motor_layout="three")
    with pytest.raises(ValueError, match="even number of sections, got 7"):
        params(sections=7, motor_layout="two")
    with pytest.raises(ValueError, match="support must be one of floating, clamped, got 'bolted'"):
        params(support="bolted")
    p = params(sections=6)
    for bad in (-1.0, float("nan"), 6.0):
        with pytest.raises(ValueError, match=f"tension_n must lie in .*got {bad!r}"):
            ring.ring_rollout(G, p, [0.0, 0.5, 1.0], [1.0, bad, 1.0])
    with pytest.raises(ValueError, match="friction_nms must be finite and >= 0, got -0.1"):
        ring.make_ring_model(G, p, 1, -0.1)
    with pytest.raises(ValueError, match="phi0 must lie in .* got 3 deg"):
        ring.make_ring_state(ring.make_ring_model(G, p, 1), math.radians(3.0))


def test_ring_file_errors_name_the_key(tmp_path):
    text = ring.RING_FILE.read_text()
    bad = tmp_path / "ring.toml"
    bad.write_text(text.replace("motors = 1 ", 'motor_layout = "three" '))
    with pytest.raises(ConfigError, match=r"ring.motor_layout must be one of one, two, got 'three'"):
        ring.load_ring(bad)
    bad.write_text(text.replace("motors = 1 ", 'motor_layout = "two" '))  # the old key still reads
    assert ring.load_ring(bad).motors == 2
    bad.write_text(text.replace("motors = 1 ", "motors = 5 "))
    with pytest.raises(ConfigError, match=r"ring.toml: motors = 5 .* divisible by 5, got 24$"):
        ring.load_ring(bad)
    bad.write_text(text.replace("motors = 1 ", 'motors = 2\nmotor_layout = "two" '))
    with pytest.raises(ConfigError, match=r"not both"):
        ring.load_ring(bad)
    bad.write_text(text.replace('grading = "uniform"', 'grading = "custom"\npulley_radii_m = [0.01, 0.02]'))
    with pytest.raises(ConfigError, match=r"pulley_radii_m of 3 N/M = 72 .* got 2"):
        ring.load_ring(bad)
    bad.write_text(text.replace("sections = 24", "sections = 2"))
    with pytest.raises(ConfigError, match=r"ring.sections must be >= 3, got 2"):
        ring.load_ring(bad)
    bad.write_text(text.replace("damper_nms = 0.0 ", "damper_nms = 0.0004 "))
    assert ring.load_ring(bad).hinge_damper_nms == 0.0004
    bad.write_text(text.replace("damper_nms = 0.0 ", "damper_nms = -1.0 "))
    with pytest.raises(ConfigError, match=r"hinges.damper_nms must be >= 0, got -1"):
        ring.load_ring(bad)
    bad.write_text(text + "\n[extra]\nx = 1\n")
    with pytest.raises(ConfigError, match=r"unknown section \[extra\]"):
        ring.load_ring(bad)


def test_rollout_csv_command(tmp_path):
    from train.commands import truss_rollout as rollout_cli
    from train.structures.ring import ring_csv_columns

    schedule = tmp_path / "in.csv"
    schedule.write_text("t_s,tension_n\n0,1.0\n0.5,0.4\n1.0,0.4\n")
    out = tmp_path / "out.csv"
    rc = rollout_cli.main(["--structure", "ring", "--sections", "6", "--tension-csv", str(schedule), "--out", str(out)])
    assert rc == 0
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == ring_csv_columns(6)
    assert len(lines) == 1 + 21  # t = 0 .. 1.0 s
    row = np.array(lines[1].split(","), dtype=float)
    assert row[0] == 0.0 and row[1] == pytest.approx(G.phi0_rad) and row[13] == pytest.approx(1.0)
    row = np.array(lines[12].split(","), dtype=float)  # t = 0.55 s: the second row's tension
    assert row[13] == pytest.approx(0.4)
    schedule.write_text("t_s,tension_n\n0,1.0\n1.0,-0.4\n")
    assert (
        rollout_cli.main(["--structure", "ring", "--sections", "6", "--tension-csv", str(schedule), "--out", str(out)])
        == 2
    )
    schedule.write_text("t_s,tension_n\n0,1.0\n1.0,0.4\n")
    assert (
        rollout_cli.main(["--structure", "ring", "--sections", "2", "--tension-csv", str(schedule), "--out", str(out)])
        == 2
    )


def test_rollout_cli_replays_a_design_file_with_a_tension_per_motor(tmp_path, capsys):
    """--ring-file: a design of its own (here three motors on a 6-section ring); the table gives
    one tension for every motor or a column per motor, and motor m's cable carries its own."""
    from train.commands import truss_rollout as rollout_cli

    design = tmp_path / "m3.toml"
    design.write_text(re.sub(r"^motors = 1\b", "motors = 3", ring.RING_FILE.read_text(), flags=re.M))
    per_motor = tmp_path / "per-motor.csv"
    per_motor.write_text("t_s,tension_0_n,tension_1_n,tension_2_n\n0,0.3,0.6,0.9\n1.0,0.3,0.6,0.9\n")
    out = tmp_path / "out.csv"
    base = ["--structure", "ring", "--ring-file", str(design), "--sections", "6", "--out", str(out)]
    assert rollout_cli.main(base + ["--tension-csv", str(per_motor)]) == 0
    row = np.array(out.read_text().splitlines()[1].split(","), dtype=float)
    tension = row[13:19]  # tension_<k>_n arriving at each section's top pulley at t = 0
    assert tension[0] == pytest.approx(0.3) and tension[2] == pytest.approx(0.6) and tension[4] == pytest.approx(0.9)
    assert tension[1] < tension[0] and tension[3] < tension[2], "capstan loss along each motor's two sections"
    one = tmp_path / "one.csv"
    one.write_text("t_s,tension_n\n0,0.6\n1.0,0.6\n")
    assert rollout_cli.main(base + ["--tension-csv", str(one)]) == 0
    row = np.array(out.read_text().splitlines()[1].split(","), dtype=float)
    np.testing.assert_allclose(row[13:19:2], 0.6)
    capsys.readouterr()
    # a column per motor of another design, a ring file for the section, a missing file: one line each
    two = tmp_path / "two.csv"
    two.write_text("t_s,tension_0_n,tension_1_n\n0,0.3,0.6\n1.0,0.3,0.6\n")
    for argv, message in (
        (base + ["--tension-csv", str(two)], "header must be t_s,tension_n or t_s,tension_0_n,tension_1_n,tension_2_n"),
        (
            ["--structure", "section", "--ring-file", str(design), "--torque-csv", str(one), "--out", str(out)],
            "--ring-file is not read with --structure section (it goes with --structure ring)",
        ),
        (
            ["--structure", "section", "--tension-csv", str(one), "--torque-csv", str(one), "--out", str(out)],
            "--tension-csv is not read with --structure section",
        ),
        (base + ["--torque-csv", str(one)], "--torque-csv is not read with --structure ring"),
        (
            base[:2] + ["--ring-file", str(tmp_path / "nope.toml"), "--tension-csv", str(one), "--out", str(out)],
            "--ring-file not found",
        ),
        (base[:4] + ["--sections", "8", "--tension-csv", str(one), "--out", str(out)], "--sections 8 with"),
    ):
        assert rollout_cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)


def test_bench_ring_reports_a_rate():
    from train.structures.ring import bench_ring

    rate = bench_ring(4, 6, "cpu", steps=2, dtype=wp.float64, repeats=1)
    assert rate > 0.0


def test_bench_of_whole_deployments_times_rings_that_deploy(capsys):
    """--deployment times the episode the bench's light window leaves out: every ring latches."""
    from train.commands import truss_bench as bench
    from train.structures.ring import bench_ring_deployment

    rate, last_latch_s = bench_ring_deployment(4, 6, "cpu", repeats=1)
    assert rate > 0.0 and 0.0 < last_latch_s < 15.0
    argv = ["--structure", "ring", "--sizes", "2", "--sections", "6", "--steps", "2", "--repeats", "1", "--deployment"]
    assert bench.main(argv) == 0
    header, row = capsys.readouterr().out.strip().splitlines()[-2:]
    assert "whole deployment" in header and "last latch s" in header
    assert len(row.split()) == 6 and row.split()[2] == "serial" and 0.0 < float(row.split()[-1]) < 15.0


def test_bench_times_both_step_kernels_side_by_side(capsys):
    """--ring-kernels: the thread per ring and the block per ring, on the same rings, one row each;
    both deploy them alike."""
    from train.commands import truss_bench as bench

    argv = ["--structure", "ring", "--sizes", "2", "--sections", "6", "--steps", "2", "--repeats", "1"]
    assert bench.main([*argv, "--deployment", "--ring-kernels", "serial,lanes"]) == 0
    rows = [line.split() for line in capsys.readouterr().out.strip().splitlines()[-2:]]
    assert [r[2] for r in rows] == ["serial", "lanes"]
    assert rows[0][-1] == rows[1][-1]  # the same median last latch
    assert bench.main([*argv, "--ring-kernels", "serial,fast"]) == 2
    assert "--ring-kernels takes serial and lanes, got 'fast'" in capsys.readouterr().err


@pytest.mark.skipif(not wp.is_cuda_available(), reason="no CUDA device")
def test_cuda_graph_step_matches_cpu():
    p = params(sections=24)
    rng = np.random.default_rng(2)
    friction = rng.uniform(0.0005, 0.0015, (64, 24, 3))
    out = {}
    for device in ("cpu", "cuda:0"):
        model = ring.make_ring_model(G, p, 64, friction, dtype=wp.float64, device=device)
        state, control = ring.make_ring_state(model), ring.make_ring_control(model)
        control.tension_n.fill_(float(ring.tension_from_command(0.3, p.tension_max_n)))
        if device == "cpu":
            for _ in range(40):
                ring.ring_step(model, state, control)
        else:
            with wp.ScopedCapture(device=device) as capture:
                for _ in range(40):
                    ring.ring_step(model, state, control)
            wp.capture_launch(capture.graph)
        out[device] = state.phi_rad.numpy()
    np.testing.assert_allclose(out["cuda:0"], out["cpu"], atol=1e-9)


# --- actuation designs: M motors, pulley gradings, the real cable, friction scatter ------------
@functools.cache
def symmetric_reference_cached(steps, level, n):
    command = varying(steps, level)
    return command, symmetric_reference(command[:, 0] * RING.tension_max_n, n, 0.001)


SYMMETRIC_DESIGNS = [dict(capstan_mu=0.0), dict(grading="capstan", capstan_mu=0.01)]


@pytest.mark.parametrize("design", SYMMETRIC_DESIGNS, ids=["mu0", "capstan-graded"])
@pytest.mark.parametrize("motors", [1, 2, 3, 4, 6, 24])
def test_symmetric_designs_are_the_one_dof_ring(motors, design):
    """Every hinge gets r_p T (no capstan loss, or pulleys graded for the real cable's mu_p):
    whatever the number of motors, all commanded alike, the 24 sections keep one angle, that of
    the symmetric one-degree-of-freedom ring, and latch together."""
    p = params(sections=24, motors=motors, **design)
    command, (ref_phi, ref_latch) = symmetric_reference_cached(60, 0.5, 24)
    run = rollout(p, np.repeat(command, motors, axis=1), friction=0.001)
    assert np.max(np.ptp(run["phi_rad"], axis=1)) < 1e-6
    assert np.max(np.ptp(run["phidot_rad_s"], axis=1)) < 1e-6
    assert np.max(np.abs(run["phi_rad"][:, 0] - ref_phi)) < 1e-5
    assert np.all(run["hinge_mode"][-1] == ring.MODE_LATCHED)
    np.testing.assert_allclose(run["t_latch_s"], ref_latch[0], atol=1e-5)
    np.testing.assert_allclose(run["phidot_latch_rad_s"], ref_latch[1], rtol=1e-4)


@pytest.mark.parametrize("motors", [3, 4, 12])
def test_each_motor_reels_its_own_cable(motors):
    """Motor m at vertical m N/M pulls sections m N/M .. (m + 1) N/M - 1; the tension falls by
    exp(-mu_p beta) at every pulley from its motor on."""
    p = params(sections=12, motors=motors)
    commands = np.linspace(0.1, 0.9, motors)
    run = rollout(p, commands[None, :])
    per = 12 // motors
    decay = math.exp(-p.capstan_mu * p.wrap_angle_rad)
    expected = np.repeat(commands, per) * decay ** (3 * np.tile(np.arange(per), motors))
    np.testing.assert_allclose(run["tension_n"][0], expected * p.tension_max_n, rtol=1e-12)
    motor, _ = ring.cable_layout(p)
    assert motor.tolist() == np.repeat(np.arange(motors), per).tolist()


def test_pulley_gradings():
    """uniform: r_p; capstan: r_p exp(mu_design beta i), so the cable arm r_i exp(-mu_p beta i)
    is r_p for the design's cable and falls as exp(-(mu_p - mu_design) beta i) for another;
    custom: one cable's radii repeated on every cable, or every pulley's."""
    p = params(sections=6, motors=2, grading="capstan")
    beta, i = p.wrap_angle_rad, ring.pulley_index(p)
    assert i[:, 0].tolist() == [0, 3, 6, 0, 3, 6]
    np.testing.assert_allclose(ring.pulley_radii(p), p.pulley_radius_m * np.exp(0.01 * beta * i), rtol=1e-15)
    np.testing.assert_allclose(ring.cable_arms_m(p), p.pulley_radius_m, rtol=1e-15)
    arms = ring.cable_arms_m(p, capstan_mu=np.array([0.01, 0.013]))  # per ring
    assert arms.shape == (2, 6, 3)
    np.testing.assert_allclose(arms[1], p.pulley_radius_m * np.exp(-0.003 * beta * i), rtol=1e-14)
    q = params(sections=6, motors=2, grading="capstan", design_capstan_mu=0.02)
    np.testing.assert_allclose(ring.cable_arms_m(q), p.pulley_radius_m * np.exp(0.01 * beta * i), rtol=1e-14)
    one_cable = np.linspace(0.01, 0.018, 9)
    c = params(sections=6, motors=2, grading="custom", pulley_radii_m=one_cable.tolist())
    np.testing.assert_array_equal(ring.pulley_radii(c), np.tile(one_cable, 2).reshape(6, 3))
    every = np.linspace(0.01, 0.02, 18)
    c = params(sections=6, motors=2, grading="custom", pulley_radii_m=every)
    np.testing.assert_array_equal(ring.pulley_radii(c), every.reshape(6, 3))
    np.testing.assert_array_equal(ring.pulley_radii(params(sections=6, pulley_radii_m=every)), 0.01)


def test_real_capstan_mu_per_ring():
    """make_ring_model(capstan_mu=(R,)): ring i of the batch is the ring alone with its mu_p;
    graded for 0.01, the ring with 0.01 stays symmetric, those with 0.013 and 0 do not."""
    p = params(sections=6, motors=2, grading="capstan")
    mus = np.array([0.01, 0.013, 0.0])

    def run(mu, rings):
        model = ring.make_ring_model(G, p, rings, 0.001, dtype=wp.float64, capstan_mu=mu)
        state, control = ring.make_ring_state(model), ring.make_ring_control(model)
        control.tension_n.fill_(float(ring.tension_from_command(0.05, p.tension_max_n)))
        for _ in range(10):
            ring.ring_step(model, state, control)
        return state.phi_rad.numpy()

    phi = run(mus, 3)
    assert np.ptp(phi[0]) < 1e-9 and np.ptp(phi[1]) > 1e-4 and np.ptp(phi[2]) > 1e-3
    assert np.all(phi < math.pi - 0.1), "the check must cover moving rings"
    for k, mu in enumerate(mus):
        np.testing.assert_array_equal(run(mu, 1)[0], phi[k])
    with pytest.raises(ValueError, match=r"capstan_mu must be a scalar or one value per ring \(3,\), got shape \(2,\)"):
        ring.make_ring_model(G, p, 3, capstan_mu=[0.01, 0.02])
    with pytest.raises(ValueError, match="capstan_mu must be finite and >= 0, got -0.1"):
        ring.make_ring_model(G, p, 1, capstan_mu=-0.1)


def test_energy_balance_with_graded_pulleys_and_two_motors():
    """Hinge work = sum T_m r_i exp(-mu_p beta i) dtheta_i, motor work = sum T_m r_i dtheta_i
    (the cable reeled in over every pulley), kinetic energy = hinge work - friction loss."""
    rng = np.random.default_rng(6)
    friction = rng.uniform(0.0005, 0.0015, (1, 8, 3))
    p = params(sections=8, motors=2, grading="capstan", design_capstan_mu=0.02, capstan_mu=0.01)
    command = np.concatenate([varying(40, 0.04), 0.7 * varying(40, 0.04)], axis=1)
    run = rollout(p, command, friction=friction)
    free = np.all(run["hinge_mode"] == ring.MODE_FREE, axis=1)
    end = int(np.argmin(free)) - 1 if not free.all() else len(free) - 1
    assert end > 20, "the check must cover most of the deployment"
    phi, phidot = run["phi_rad"], run["phidot_rad_s"]
    kinetic = [
        kinetic_energy(p, phi[s], phidot[s], run["base_pos_m"][s], run["base_vel_m_s"][s]) for s in range(end + 1)
    ]
    motor, _ = ring.cable_layout(p)
    t_motor = command[:end][:, motor] * p.tension_max_n  # (steps, N)
    dtheta = np.diff(phi[: end + 1], axis=0)
    dpsi = np.diff(psi_of(phi[: end + 1]), axis=0)
    angles = np.stack([dtheta, dpsi, dtheta], axis=-1)  # top, diagonal, bottom
    hinge = np.cumsum(np.sum(t_motor[..., None] * ring.cable_arms_m(p) * angles, axis=(1, 2)))
    motor_work = np.cumsum(np.sum(t_motor[..., None] * ring.pulley_radii(p) * angles, axis=(1, 2)))
    np.testing.assert_allclose(run["hinge_work_j"][1 : end + 1], hinge, rtol=1e-6)
    np.testing.assert_allclose(run["motor_work_j"][1 : end + 1], motor_work, rtol=1e-6)
    balance = np.asarray(kinetic[1:]) - kinetic[0] - (hinge - run["friction_loss_j"][1 : end + 1])
    assert np.max(np.abs(balance)) < 1e-4 * hinge[-1]
    # graded for 0.02 on a cable of 0.01: the far hinges get more than r_p T, the motor pays for it
    assert np.all(motor_work[5:] > hinge[5:])


def test_a_hinge_damper_brakes_each_hinge_beside_its_friction():
    """hinge_damper_nms d: every V hinge is braked by (its friction + d) phi'. The ring with
    scattered friction c and dampers d moves as the ring with friction c + d (float64), its
    friction loss counting the dampers', and differently from the undamped ring."""
    rng = np.random.default_rng(11)
    friction = rng.uniform(0.0005, 0.0015, (1, 8, 3))
    command = np.concatenate([varying(120, 0.04), 0.8 * varying(120, 0.04)], axis=1)
    damped = rollout(params(sections=8, motors=2, hinge_damper_nms=0.0003), command, friction=friction)
    shifted = rollout(params(sections=8, motors=2), command, friction=friction + 0.0003)
    undamped = rollout(params(sections=8, motors=2), command, friction=friction)
    for key in ("phi_rad", "phidot_rad_s"):
        np.testing.assert_allclose(damped[key], shifted[key], rtol=0, atol=1e-12)
    np.testing.assert_allclose(damped["friction_loss_j"], shifted["friction_loss_j"], rtol=1e-9)
    assert np.max(np.abs(damped["phi_rad"] - undamped["phi_rad"])) > 1e-3
    with pytest.raises(ConfigError, match=r"^hinge_damper_nms must be finite and >= 0, got -0.001$"):
        params(hinge_damper_nms=-0.001)


def test_designs_that_do_not_fit_are_refused_in_one_line():
    with pytest.raises(
        ConfigError,
        match=r"^motors = 5 \(evenly spaced, motor j at vertical j N/M\) needs a "
        r"number of sections divisible by 5, got 24$",
    ):
        params(sections=24, motors=5)
    with pytest.raises(ConfigError, match=r"^motors must be an integer >= 1, got 0$"):
        params(motors=0)
    with pytest.raises(ConfigError, match=r"^grading must be one of uniform, capstan, custom, got 'cone'$"):
        params(grading="cone")
    with pytest.raises(ConfigError, match=r"^grading 'custom' needs pulley_radii_m of 3 N/M = 18 .* got 4$"):
        params(sections=12, motors=2, grading="custom", pulley_radii_m=[0.01] * 4)
    with pytest.raises(ConfigError, match=r"^pulley_radii_m must be finite and > 0, got -0.01$"):
        params(sections=6, grading="custom", pulley_radii_m=[0.01] * 17 + [-0.01])
    # the old keyword still names M = 1 and 2, also through dataclasses.replace
    assert params(motor_layout="two").motors == 2
    assert dataclasses.replace(params(motors=3), motor_layout="one").motor_layout == "one"
    assert params(motors=3).motor_layout == "3" and params(motor_layout="3").motors == 3


def test_friction_scatter_is_seeded_and_within_its_band():
    f = ring.friction_scatter_nms([0.0005, 0.001], 24, 0.1, seed=4)
    assert f.shape == (2, 24, 3)
    ratio = f / np.array([0.0005, 0.001])[:, None, None]
    assert ratio.min() >= 0.9 and ratio.max() <= 1.1 and np.ptp(ratio) > 0.15
    np.testing.assert_array_equal(f, ring.friction_scatter_nms([0.0005, 0.001], 24, 0.1, seed=4))
    assert not np.array_equal(f, ring.friction_scatter_nms([0.0005, 0.001], 24, 0.1, seed=5))
    np.testing.assert_array_equal(ring.friction_scatter_nms(0.001, 6, 0.0), 0.001)
    with pytest.raises(ValueError, match="scatter must lie in"):
        ring.friction_scatter_nms(0.001, 6, 1.5)


def test_the_control_is_the_motor_tension_held_within_zero_and_t_max():
    """RingControl holds newtons: a negative tension acts as none, one above T_max as T_max;
    tension_from_command(a) is clip(a, 0, 1) T_max in the kernel's scalar type."""
    p = params(sections=6)
    for dtype in (wp.float32, wp.float64):
        np_dtype = wp.dtype_to_numpy(dtype)
        a = np.array([-0.5, 0.0, 0.3, 1.0, 7.0])
        tension = ring.tension_from_command(a, p.tension_max_n, dtype)
        assert tension.dtype == np_dtype
        np.testing.assert_array_equal(tension, np.clip(a.astype(np_dtype), 0, 1) * np_dtype(p.tension_max_n))
        model = ring.make_ring_model(G, p, 5, 0.001, dtype=dtype)
        state, control = ring.make_ring_state(model), ring.make_ring_control(model)
        t_max = p.tension_max_n
        control.tension_n.assign(np.array([[-1.0], [0.0], [t_max], [3.0 * t_max], [0.4 * t_max]], dtype=np_dtype))
        for _ in range(5):
            ring.ring_step(model, state, control)
        phi, tension_n = state.phi_rad.numpy(), state.tension_n.numpy()
        np.testing.assert_array_equal(phi[0], phi[1])  # a cable can only pull
        np.testing.assert_array_equal(tension_n[0], 0.0)
        np.testing.assert_array_equal(phi[2], phi[3])  # the motor gives at most T_max
        assert tension_n[3, 0] == np_dtype(t_max)
        assert phi[1].max() < phi[4].max() < phi[2].max()


# --- the latch record in float32 ---------------------------------------------------------------
def run_until_latched(p, commands, friction, dtype, phi0=None):
    """Step until every hinge latches (or the commands end): (state, step of each latch)."""
    model = ring.make_ring_model(G, p, 1, friction, dtype=dtype)
    state, control = ring.make_ring_state(model, phi0), ring.make_ring_control(model)
    step_of = np.full(p.sections, -1)
    for s, cmd in enumerate(commands):
        control.tension_n.assign(ring.tension_from_command(cmd, p.tension_max_n, dtype).reshape(1, -1))
        ring.ring_step(model, state, control)
        mode = state.hinge_mode.numpy()[0]
        step_of[(mode == ring.MODE_LATCHED) & (step_of < 0)] = s
        if np.all(mode == ring.MODE_LATCHED):
            break
    return state, step_of


def test_float32_slow_arrival_is_recorded_within_its_step():
    """A ring creeping to straight (5 mrad/s) enters float32's 3e-3 rad latch zone some 0.6 s
    before it is straight: the record is the zone edge's, inside the step that latched it
    (extrapolated at that speed it came after the run), at no more than float64's rate."""
    p = params(sections=6, capstan_mu=0.0, substeps=1)
    commands = np.full((60, 1), 1e-4)
    s32, step32 = run_until_latched(p, commands, 0.001, wp.float32, phi0=math.pi - 0.01)
    s64, _ = run_until_latched(p, commands, 0.001, wp.float64, phi0=math.pi - 0.01)
    t32 = s32.t_latch_s.numpy()[0].astype(float)
    v32 = s32.phidot_latch_rad_s.numpy()[0].astype(float)
    assert np.all(step32 >= 0) and np.all(s64.hinge_mode.numpy() == ring.MODE_LATCHED)
    np.testing.assert_array_less(step32 * DT - 1e-6, t32)
    np.testing.assert_array_less(t32, (step32 + 1) * DT + 1e-6)
    assert np.all(t32 <= s64.t_latch_s.numpy()[0])
    v64 = s64.phidot_latch_rad_s.numpy()[0]
    assert np.all((v32 > 0.5 * v64) & (v32 < 1.05 * v64))


def test_float32_whip_near_straight_is_recorded_within_the_rings_energy():
    """24 sections, capstan loss, a varying profile and +-10 % friction per hinge: in float32 the
    last free pair whips far beyond the energy the ring has (the impact takes 1e4 J where float64
    takes < 1 J), the old record showed 8500 rad/s; now every latch is recorded within the step
    and at a rate like float64's."""
    rng = np.random.default_rng(1)
    lvl, per, ph = rng.uniform(0.01, 0.3, 128), rng.uniform(0.5, 4, 128), rng.uniform(0, 6, 128)
    nominal = rng.uniform(0.0005, 0.0015, (128, 1, 1))
    friction = (nominal * rng.uniform(0.9, 1.1, (128, 24, 3)))[22:23]
    t = np.arange(300) * DT
    commands = np.clip(lvl[22] * (1 + 0.8 * np.sin(t / per[22] + ph[22])), 0, 1)[:, None]
    s32, step32 = run_until_latched(RING, commands, friction, wp.float32)
    s64, _ = run_until_latched(RING, commands, friction, wp.float64)
    assert s32.impact_loss_j.numpy()[0] > 1e3 * s64.impact_loss_j.numpy()[0], "this ring must whip in float32"
    assert np.all(s32.hinge_mode.numpy() == ring.MODE_LATCHED) and np.all(s64.hinge_mode.numpy() == ring.MODE_LATCHED)
    t32 = s32.t_latch_s.numpy()[0].astype(float)
    np.testing.assert_array_less(step32 * DT - 1e-6, t32)
    np.testing.assert_array_less(t32, (step32 + 1) * DT + 1e-6)
    np.testing.assert_allclose(t32, s64.t_latch_s.numpy()[0], atol=0.05)
    v32, v64 = s32.phidot_latch_rad_s.numpy()[0], s64.phidot_latch_rad_s.numpy()[0]
    assert v32.max() < 1.5 * v64.max()


def test_training_bench_times_the_ring_env_beside_a_zero_cost_env(capsys, tmp_path):
    """--structure training --ring-control: both learners (rsl-rl's loop, the device learner) on the
    ring env of a design, and on a zero-cost env of the same shapes and networks."""
    from train.commands import truss_bench as bench

    argv = ["--structure", "training", "--sizes", "8", "--iterations", "1", "--repeats", "2"]
    js = tmp_path / "b.json"
    assert bench.main([*argv, "--ring-control", "assets/ring-control/m24-uniform.toml", "--json", str(js)]) == 0
    header, row = capsys.readouterr().out.strip().splitlines()[-2:]
    assert "rsl_rl ring env steps/s" in header and "device ring env steps/s" in header
    assert "rsl_rl zero-cost steps/s" in header and "device zero-cost steps/s" in header
    envs, *rates = (float(x) for x in row.split())
    assert envs == 8 and len(rates) == 4 and min(rates) > 0
    (saved,) = json.loads(js.read_text())["rows"]
    assert saved["device_env_steps_per_s"] == pytest.approx(rates[1], rel=1e-3)
    assert bench.main(["--structure", "ring", "--ring-control", "assets/ring-control/m24-uniform.toml"]) == 2
    assert (
        "--ring-control is not read with --structure ring (it goes with --structure training)"
        in capsys.readouterr().err
    )


def test_a_ring_file_that_is_not_utf8_text_is_named(tmp_path):
    bad = tmp_path / "ring.toml"
    bad.write_text(ring.RING_FILE.read_text(), encoding="utf-16")
    with pytest.raises(ConfigError) as err:
        ring.load_ring(bad)
    assert str(err.value).startswith(f"{bad}: not a UTF-8 text file")


@pytest.mark.parametrize(
    "edit, says",
    [
        # each bound where the integrator stops holding (kernels/bounds.py says why), named with its key
        (("substeps = 1 ", "substeps = 1000 "), "integration.substeps must be <= 64, got 1000"),
        (("capstan_mu = 0.01", "capstan_mu = 1000.0"), "cable.capstan_mu must be <= 1, got 1000.0"),
        (("tension_max_n = 5.0", "tension_max_n = 1e308"), "cable.tension_max_n must be <= 1000, got 1e+308"),
        (("tension_max_n = 5.0", "tension_max_n = 100.0"), "hinge torque of 1 N m, above the 0.2 N m"),
        (("phi_min_deg = 5.0", "phi_min_deg = 60.0"), "hinges.phi_min_deg = 60 deg must be below the section's phi0"),
        (("friction_nms = 0.001 ", "friction_nms = 0.05 "), "hinges.friction_nms, plus the design's hinge damper"),
        (("damper_nms = 0.0 ", "damper_nms = 0.006 "), "hinges.friction_nms, plus the design's hinge damper"),
    ],
)
def test_ring_file_values_past_the_integrators_bounds_are_refused_naming_file_and_key(tmp_path, edit, says):
    bad = tmp_path / "ring.toml"
    bad.write_text(ring.RING_FILE.read_text().replace(*edit))
    with pytest.raises(ConfigError) as err:
        ring.load_ring(bad)
    assert str(err.value).startswith(str(bad)) and says in str(err.value) and "\n" not in str(err.value)


def test_the_design_bounds_hold_on_every_path_into_the_kernel():
    """A RingParams built in code (a policy.json's, a ring-control file's) meets the same bounds:
    the model refuses what load_ring refuses."""
    with pytest.raises(ValueError, match="substeps must lie in \\[1, 64\\]"):
        params(substeps=65)
    with pytest.raises(ValueError, match="capstan_mu must lie in \\[0, 1\\]"):
        params(capstan_mu=1.5)
    with pytest.raises(ValueError, match="tension_max_n must be <= 1000"):
        params(tension_max_n=1e308)
    with pytest.raises(ValueError, match="hinge torque of 1 N m, above the 0.2 N m"):
        ring.make_ring_model(G, params(sections=6, tension_max_n=100.0), 1)
    with pytest.raises(ValueError, match="capstan_mu must lie in \\[0, 1\\]"):  # a ring's real cable
        ring.make_ring_model(G, params(sections=6), 2, capstan_mu=[0.01, 5.0])
