"""What differs between the model and a real truss (envs/mismatch.py), in the kernel and the env.

The kernel takes per-env rod masses and per-hinge frictions as arrays, so thousands of different
sections run in one launch; where they are nominal it computes exactly what it always did. The
env draws them (and the initial angle, the torque's scale, a delay, sensor noise) at every reset
when a case has a [mismatch] table, and draws nothing when it has none.
"""

import dataclasses
import math

import numpy as np
import pytest
import torch
import warp as wp

from envs import mismatch as mm
from envs.cases import CASE_NUMBERS, ConfigError, load_case, load_case_file
from envs.evaluate import evaluate_draws
from envs.section_env import SectionDeployEnv
from kernels import section
from kernels.geometry import load_section

G = load_section()
RNG = np.random.default_rng(7)


def run(model, torque_nm, phi0=None, steps=None):
    """phi and phidot after every control step, and the latch record, under a (steps, n) schedule."""
    state, control = section.make_state(model, phi0), section.make_control(model)
    phis, vels = [], []
    for u in torque_nm[:steps]:
        control.torque_nm.assign(u.astype(wp.dtype_to_numpy(model.dtype)))
        section.step(model, state, control)
        phis.append(state.phi_rad.numpy().copy())
        vels.append(state.phidot_rad_s.numpy().copy())
    return np.array(phis), np.array(vels), state.t_latch_s.numpy(), state.phidot_latch_rad_s.numpy()


def schedule(n, steps=300):
    u = RNG.uniform(0.0, 0.3, (steps, n)) * G.u_max_nm
    u[:, 0] = G.u_max_nm  # one env latches fast (the finer steps near straight)
    return u


# --- the kernel ----------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [wp.float32, wp.float64])
def test_nominal_per_env_arrays_compute_exactly_the_shared_model(dtype):
    n = 16
    friction = RNG.uniform(0.0, 0.002, n)
    u = schedule(n)
    shared = run(section.make_model(G, n, friction, dtype=dtype), u)
    per_env = run(
        section.make_model(
            G, n, dtype=dtype, hinge_friction_nms=np.stack([friction] * 3, axis=1), rod_mass_factors=np.ones((n, 8))
        ),
        u,
    )
    assert (shared[2] > 0).sum() >= 2  # some latch inside the episode
    for a, b in zip(shared, per_env):
        assert np.array_equal(a, b)


def kinetic_inertia(phi, factors):
    """M(phi) = sum over rods of f m/3 (|vP|^2 + vP.vQ + |vQ|^2), endpoint velocities by central
    differences of kernels.section.rod_endpoints (positions only, not the kernel's formula)."""
    h = 1e-6
    v = (section.rod_endpoints(G, phi + h) - section.rod_endpoints(G, phi - h)) / (2 * h)  # (8, 2, 3)
    masses = np.array([G.vertical_mass_kg] * 2 + [G.horizontal_half_mass_kg] * 4 + [G.diagonal_half_mass_kg] * 2)
    vp, vq = v[:, 0], v[:, 1]
    return float(np.sum(factors * masses / 3 * ((vp * vp).sum(1) + (vp * vq).sum(1) + (vq * vq).sum(1))))


def test_rod_masses_enter_the_inertia_rod_by_rod():
    n = 6
    factors = RNG.uniform(0.5, 1.5, (n, 8))
    factors[0] = 1.0
    model = section.make_model(G, n, 0.001, dtype=wp.float64, rod_mass_factors=factors)
    for phi in (0.2, 1.0, 2.0, 3.0, 3.13):
        for env in range(n):
            m = section.inertia_terms(model, [phi], env=env)[0, 0]
            assert m == pytest.approx(kinetic_inertia(phi, factors[env]), rel=1e-7)


def test_left_vertical_is_fixed_and_adds_no_inertia():
    f = np.ones(8)
    f[section.ROD_NAMES.index("vertical_left")] = 3.0
    assert np.allclose(section.inertia_coefficients(G, f), section.inertia_coefficients(G))


def test_envs_with_different_masses_and_hinges_in_one_launch_run_as_each_alone():
    n = 5
    factors, hinges = RNG.uniform(0.9, 1.1, (n, 8)), RNG.uniform(0.0003, 0.002, (n, 3))
    u = schedule(n)
    batch = run(section.make_model(G, n, dtype=wp.float64, hinge_friction_nms=hinges, rod_mass_factors=factors), u)
    for i in range(n):
        alone = run(
            section.make_model(
                G, 1, dtype=wp.float64, hinge_friction_nms=hinges[i : i + 1], rod_mass_factors=factors[i : i + 1]
            ),
            u[:, i : i + 1],
        )
        np.testing.assert_array_equal(batch[0][:, i], alone[0][:, 0])


def test_only_the_sum_of_top_and_bottom_hinge_friction_matters():
    # both turn at phidot: (0.0005, d, 0.0015) is (0.001, d, 0.001) in the reduced model
    u = schedule(2)[:, :1].repeat(2, axis=1)
    m = section.make_model(G, 2, dtype=wp.float64, hinge_friction_nms=[[0.0005, 0.002, 0.0015], [0.001, 0.002, 0.001]])
    phi = run(m, u)[0]
    np.testing.assert_allclose(phi[:, 0], phi[:, 1], rtol=0, atol=1e-12)


def test_energy_balance_with_a_different_diagonal_hinge_friction():
    """dKE = torque work - sum_hinges c_i omega_i^2 dt, with omega_top = omega_bottom = phidot and
    omega_diag = dpsi/dt from psi(phi) (kernels.section.psi_rad), on a fine control grid."""
    dt = 0.002
    g = dataclasses.replace(G, control_dt_s=dt, episode_s=6.0)
    c_t, c_d, c_b = 0.0005, 0.004, 0.0007
    model = section.make_model(g, 1, dtype=wp.float64, hinge_friction_nms=[c_t, c_d, c_b])
    torque = np.full((3000, 1), 0.3 * G.u_max_nm)
    phi, vel, t_latch, _ = run(model, torque)
    phi = np.concatenate([[G.phi0_rad], phi[:, 0]])
    vel = np.concatenate([[0.0], vel[:, 0]])
    keep = phi < G.phi_latch_rad - 0.3  # well before the latch, where psi' is largest (~0.66)
    assert keep.sum() > 1000 and phi[keep].max() > 2.5
    phi, vel = phi[keep], vel[keep]
    ke = 0.5 * section.inertia_terms(model, phi)[:, 0] * vel**2
    psi = section.psi_rad(g, phi)
    work = 0.3 * G.u_max_nm * (2 * np.diff(phi) + np.diff(psi))
    dpsi_dt = np.gradient(psi, dt)
    loss_rate = (c_t + c_b) * vel**2 + c_d * dpsi_dt**2
    loss = 0.5 * (loss_rate[1:] + loss_rate[:-1]) * dt
    balance = ke[-1] - ke[0] - (work.sum() - loss.sum())
    assert abs(balance) < 2e-3 * loss.sum(), (balance, loss.sum())
    # the diagonal hinge's share is real: with it at the top and bottom's mean the loss differs
    assert c_d * np.sum(dpsi_dt**2) * dt > 0.02 * loss.sum()


def test_bad_per_env_parameters_are_refused():
    with pytest.raises(ValueError, match="rod_mass_factors"):
        section.make_model(G, 2, rod_mass_factors=[[1.0] * 7] * 2)
    with pytest.raises(ValueError, match="rod_mass_factors"):
        section.make_model(G, 1, rod_mass_factors=[1.0] * 7 + [0.0])
    with pytest.raises(ValueError, match="hinge_friction_nms"):
        section.make_model(G, 1, hinge_friction_nms=[0.001, -0.001, 0.001])


# --- the case file's [mismatch] table -------------------------------------------------------------
def test_no_case_has_a_mismatch_and_nothing_is_drawn():
    for n in CASE_NUMBERS:
        case = load_case(n)
        assert not case.mismatch.enabled
        assert SectionDeployEnv(case, 4).draws is None
    assert not load_case_file("assets/curriculum/case3-robust.toml").mismatch.enabled


def write_case(tmp_path, table: str):
    text = open("assets/cases/case3.toml").read() + "\n[mismatch]\n" + table
    path = tmp_path / "case.toml"
    path.write_text(text)
    return path


def test_mismatch_table_is_read(tmp_path):
    case = load_case_file(
        write_case(
            tmp_path,
            "rod_mass_frac = 0.1\nphi0_deg = [5, 15]\nfriction_nms = [0.0003, 0.002]\ndelay_probability = 0.5\n",
        )
    )
    assert case.mismatch == mm.Mismatch(
        rod_mass_frac=0.1, phi0_deg=(5.0, 15.0), friction_nms=(0.0003, 0.002), delay_probability=0.5
    )


@pytest.mark.parametrize(
    "table, message",
    [
        ("mass = 0.1", "unknown key mismatch.mass"),
        ("rod_mass_frac = 0.8", "rod_mass_frac must be <= 0.5"),
        ("phi0_deg = [15, 5]", "phi0_deg must be"),
        ("friction_nms = [0.001]", "friction_nms must be"),
        ("delay_probability = 2", "delay_probability must be <= 1"),
        ("phi_noise_rad = -1e-3", "phi_noise_rad must be >= 0"),
        ("phi_noise_rad = 1e-3\nnoise_probability = 1.5", "noise_probability must be <= 1"),
        ("noise_probability = 0.5", "noise_probability = 0.5 needs mismatch.phi_noise_rad"),
        # every hinge friction a draw can give, against the integrator's bound (0.0056 N m s): the
        # range's end, or the case's frictions, times the largest hinge factor
        ("friction_nms = [0.001, 0.02]", r"mismatch.friction_nms must be <= 0.0056.* got 0.02"),
        (
            "friction_nms = [0.001, 0.004]\nhinge_friction_frac = 0.5",
            r"times 1.5 \(1 \+ mismatch.hinge_friction_frac\)",
        ),
        ("hinge_friction_factors = [1.0, 1.0, 1.9]\nfriction_nms = [0.001, 0.003]", "the largest of"),
    ],
)
def test_bad_mismatch_table_is_one_clear_error(tmp_path, table, message):
    with pytest.raises(ConfigError, match=message) as err:
        load_case_file(write_case(tmp_path, table))
    assert str(err.value).startswith(str(tmp_path / "case.toml")) and "\n" not in str(err.value)


def test_the_hinge_factors_multiply_the_cases_own_frictions_too(tmp_path):
    """Without a range the env runs at the case's frictions (case.friction_nms, the evaluation's
    case.test_friction_nms), each hinge's times its factor: 0.004 x 1.9 is past the bound."""
    text = write_case(tmp_path, "hinge_friction_frac = 0.9").read_text()
    path = tmp_path / "high.toml"
    path.write_text(text.replace("test_friction_nms = [", "test_friction_nms = [0.004, "))
    with pytest.raises(ConfigError, match=r"case.test_friction_nms times 1.9 .* got 0.0076"):
        load_case_file(path)


def test_unknown_axis_is_refused():
    with pytest.raises(ConfigError, match="unknown mismatch axis"):
        mm.axis("gravity")


# --- the env's draws ------------------------------------------------------------------------------
N = 4000


def test_every_draw_lies_in_its_range():
    env = SectionDeployEnv(load_case(3), N, mismatch=mm.axis("all"), seed=1)
    phi0 = np.degrees(env.phi0.numpy())
    assert 5.0 <= phi0.min() < 5.2 and 14.8 < phi0.max() <= 15.0
    f = env.draws.rod_mass_factors.numpy()
    assert 0.9 <= f.min() < 0.91 and 1.09 < f.max() <= 1.1
    hinges = env.hinge_friction_nms().numpy()
    assert 0.0003 * 0.5 <= hinges.min() and hinges.max() <= 0.002 * 1.5
    base = env.friction_base.numpy()
    assert 0.0003 <= base.min() < 0.00031 and 0.00199 < base.max() <= 0.002
    s = env.draws.torque_scale.numpy()
    assert 0.9 <= s.min() < 0.91 and 1.09 < s.max() <= 1.1
    assert env.draws.delayed.all()
    # the kernel has each env's draws: the inertia of env i is its rods' masses
    m0 = section.inertia_coefficients(G, env.draws.rod_mass_factors.numpy())[0]
    np.testing.assert_allclose(env.inertia_views[0].numpy(), m0, rtol=1e-6)


def test_draws_are_new_at_every_reset_and_follow_the_seed():
    a = SectionDeployEnv(load_case(3), 64, mismatch=mm.axis("all"), seed=3)
    b = SectionDeployEnv(load_case(3), 64, mismatch=mm.axis("all"), seed=3)
    c = SectionDeployEnv(load_case(3), 64, mismatch=mm.axis("all"), seed=4)
    assert torch.equal(a.draws.rod_mass_factors, b.draws.rod_mass_factors)
    assert not torch.equal(a.draws.rod_mass_factors, c.draws.rod_mass_factors)
    before = a.draws.rod_mass_factors.clone()
    for _ in range(a.max_episode_length):
        a.step(torch.zeros(64, 1))
    assert not torch.equal(before, a.draws.rod_mass_factors)


def test_delay_applies_each_command_one_control_period_later():
    env = SectionDeployEnv(load_case(3), 3, mismatch=mm.Mismatch(delay_probability=1.0))
    applied = []
    commands = [0.1, 0.5, 0.2, 0.0, 0.3]
    for a in commands:
        env.step(torch.full((3, 1), a))
        applied.append(float(env.torque[0]) / G.u_max_nm)
    np.testing.assert_allclose(applied, [0.0] + commands[:-1], rtol=1e-6)


def test_torque_limit_scales_the_delivered_torque():
    env = SectionDeployEnv(load_case(3), N, mismatch=mm.Mismatch(torque_limit_frac=0.1))
    env.step(torch.ones(N, 1))
    np.testing.assert_allclose(env.torque.numpy(), G.u_max_nm * env.draws.torque_scale.numpy(), rtol=1e-6)


def test_sensor_noise_reaches_the_policy_not_the_critic():
    m = mm.Mismatch(phi_noise_rad=1e-3, phidot_noise_rad_s=0.02)
    env = SectionDeployEnv(load_case_file("assets/curriculum/case3-robust.toml"), N, mismatch=m)
    errs = []
    for _ in range(3):
        obs = env.get_observations()
        errs.append(obs["policy"][:, :2] - torch.stack([env.phi, env.phidot], -1))
        assert torch.equal(obs["critic"][:, 0], env.phi)
        env.step(torch.full((N, 1), 0.1))
    err = torch.stack(errs)
    assert err[..., 0].std().item() == pytest.approx(1e-3, rel=0.05)
    assert err[..., 1].std().item() == pytest.approx(0.02, rel=0.05)
    assert not torch.equal(errs[0], errs[1])  # fresh noise every step


def test_noise_in_a_share_of_the_episodes_only():
    """noise_probability p: each episode's sensors are noisy with probability p, the others exact;
    drawn again at every reset."""
    m = mm.Mismatch(phi_noise_rad=1e-3, phidot_noise_rad_s=0.02, noise_probability=0.3)
    env = SectionDeployEnv(load_case(3), N, mismatch=m, seed=2)
    first = env.draws.noisy.clone()
    assert first.float().mean().item() == pytest.approx(0.3, abs=0.03)
    for _ in range(env.max_episode_length):
        obs = env.get_observations()
        exact = (obs["policy"][:, :2] == torch.stack([env.phi, env.phidot], -1)).all(-1)
        assert torch.equal(exact, ~env.draws.noisy)
        env.step(torch.full((N, 1), 0.1))
    assert not torch.equal(first, env.draws.noisy)  # new draws after the episode's reset
    assert env.draws.noisy.float().mean().item() == pytest.approx(0.3, abs=0.03)


@pytest.mark.parametrize("noise_probability", [1.0, 0.5])
def test_mismatch_env_state_round_trips(noise_probability):
    m = dataclasses.replace(mm.axis("all"), noise_probability=noise_probability)
    a = SectionDeployEnv(load_case(3), 32, mismatch=m, seed=5, desync=True)
    for _ in range(40):
        a.step(torch.full((32, 1), 0.2))
    saved = a.state_dict()
    b = SectionDeployEnv(load_case(3), 32, mismatch=m, seed=9, desync=True)
    b.load_state_dict(saved)
    for _ in range(300):
        oa, ra, _, _ = a.step(torch.full((32, 1), 0.2))
        ob, rb, _, _ = b.step(torch.full((32, 1), 0.2))
    assert torch.equal(oa["policy"], ob["policy"]) and torch.equal(ra, rb)


# --- the evaluation over draws --------------------------------------------------------------------
def constant(fraction):
    return lambda obs: torch.full((obs.shape[0],), fraction * G.u_max_nm)


def test_evaluation_over_draws_is_seeded_and_reports_each_draw():
    a = evaluate_draws(constant(0.3), load_case(3), mm.axis("friction"), draws=50, seed=0)
    b = evaluate_draws(constant(0.3), load_case(3), mm.axis("friction"), draws=50, seed=0)
    c = evaluate_draws(constant(0.3), load_case(3), mm.axis("friction"), draws=50, seed=1)
    np.testing.assert_array_equal(a.t_latch_s, b.t_latch_s)
    assert not np.array_equal(a.parameters["friction_nms"], c.parameters["friction_nms"])
    assert a.latched.all()
    # a higher friction latches later under the same torque
    order = np.argsort(a.parameters["friction_nms"])
    assert np.all(np.diff(a.t_latch_s[order]) > 0)


def test_success_is_the_projects_criterion():
    r = evaluate_draws(constant(0.3), load_case(3), mm.Mismatch(), draws=1)
    assert r.latched[0] and r.t_latch_s[0] < 6.0 and not r.success()[0]  # early
    assert r.success(time_tol_s=10.0, velocity_rad_s=10.0)[0]
    assert math.isfinite(r.latch_velocity_rad_s[0])


@pytest.mark.parametrize(
    "path", ["assets/curriculum/case3-robust-mismatch.toml", "assets/curriculum/case3-tracking-mismatch.toml"]
)
def test_a_case_file_with_mismatches_trains(tmp_path, path):
    from train.commands import truss_train

    out = tmp_path / "run"
    assert (
        truss_train.main(
            [
                "--case-file",
                path,
                "--num-envs",
                "16",
                "--iterations",
                "1",
                "--steps-per-env",
                "8",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert (out / "exported" / "policy.pt").is_file()
    case = load_case_file(path)
    # the evaluation's "all" ranges, but half the episodes delayed (so that both are trained), and
    # in the residual's recipe the sensor noise in half of them
    every_episode = dataclasses.replace(case.mismatch, delay_probability=1.0, noise_probability=1.0)
    trained, evaluated = every_episode.as_dict(), mm.axis("all").as_dict()
    assert trained.keys() == evaluated.keys()
    for key, value in evaluated.items():
        assert np.allclose(trained[key], value, rtol=1e-3), key
