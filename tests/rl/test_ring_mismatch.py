"""The ring in the real world (envs/ring_mismatch.py, envs/ring_env.py, kernels.ring's per-ring rod
masses and tension slew limit, truss-eval --structure ring --mismatch): each axis and fault does
what its row of the module's table says, a ring without a mismatch is the ring it always was, and
the evaluation reports every axis."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from envs.cases import load_case
from envs.ring_control import RING_CONTROL_DIR, load_ring_control
from envs.ring_env import RingDeployEnv
from envs.ring_mismatch import RING_MISMATCH_FILE, RingMismatch, load_ring_mismatch, ring_mismatch_from_table
from kernels import ring
from kernels.configfile import ConfigError
from kernels.geometry import load_section

GEOMETRY = load_section()
CASE = load_case(3)
DAMPED = load_ring_control(RING_CONTROL_DIR / "m24-damped.toml")
PARAMS = dataclasses.replace(ring.load_ring(), **{**DAMPED.design, "sections": 6, "motors": 6})  # a drive per section


def env(mismatch=RingMismatch(), rings=8, params=PARAMS, **kw):
    return RingDeployEnv(CASE, rings, params=params, auto_reset=False, mismatch=mismatch, seed=5, **kw)


def run(e, command=0.3, steps=60):
    """A constant command to every motor; the motors' tensions over the steps (steps, R, M)."""
    tensions = []
    for _ in range(steps):
        e.step(torch.full((e.num_envs, e.num_actions), command))
        tensions.append(e.motor_tension.double().clone())
    return torch.stack(tensions)


# --- the file ---------------------------------------------------------------------------------------
def test_the_shipped_axes_are_the_issues_ranges():
    axes = load_ring_mismatch()
    assert axes["calibration"].tension_gain_frac == 0.1 and axes["tension-limit"].tension_limit_frac == 0.1
    assert axes["mass"].rod_mass_frac == 0.1 and axes["phi0"].phi0_spread_deg == 2.0
    assert axes["damper"].damper_frac == 0.2 and axes["delay"].delay_probability == 1.0
    assert axes["dead-motor"].dead_motor == "each" and axes["stuck-motor"].stuck_after_s == 2.0
    # "all": every axis but the faults, at once
    for name, key in [("noise", "phi_noise_rad"), ("noise", "phidot_noise_rad_s"), ("delay", "delay_probability")]:
        assert getattr(axes["all"], key) == getattr(axes[name], key) > 0
    for name in ("calibration", "tension-limit", "mass", "phi0", "damper"):
        changed = {k: v for k, v in dataclasses.asdict(axes[name]).items() if v != getattr(RingMismatch(), k)}
        assert changed and all(getattr(axes["all"], k) == v for k, v in changed.items()), name
    assert not axes["all"].faults


@pytest.mark.parametrize(
    "table, says",
    [
        ({"tension_gain_frac": 0.7}, "mismatch.tension_gain_frac must be <= 0.5"),
        ({"phi0_spread_deg": -1.0}, "mismatch.phi0_spread_deg must be >= 0"),
        ({"dead_motor": "all"}, "dead_motor must be 'any' or 'each' or a motor index, got 'all'"),
        ({"stuck_motor": -2}, "stuck_motor must be"),
        ({"wobble": 1.0}, "unknown key mismatch.wobble"),
    ],
)
def test_bad_mismatch_tables_are_refused_with_the_key_named(table, says):
    with pytest.raises(ConfigError) as err:
        ring_mismatch_from_table(table, "r.toml")
    assert says in str(err.value) and str(err.value).startswith("r.toml")


def test_a_fault_naming_a_motor_the_ring_lacks_is_refused():
    with pytest.raises(ConfigError, match="dead_motor must be any or each or a motor in 0..5, got 6"):
        env(RingMismatch(dead_motor=6))


def test_a_ring_control_files_mismatch_table_reaches_the_training_env(tmp_path):
    path = tmp_path / "m.toml"
    path.write_text((RING_CONTROL_DIR / "m24-damped.toml").read_text() + "\n[mismatch]\ntension_gain_frac = 0.1\n")
    control = load_ring_control(path)
    assert control.mismatch == RingMismatch(tension_gain_frac=0.1)
    assert control.env_kwargs()["mismatch"] is control.mismatch


# --- a ring without a mismatch is the ring it was -------------------------------------------------
def test_no_mismatch_and_its_nominal_kernel_arrays_step_the_same_bits():
    plain, nominal = env(mismatch=None), env(RingMismatch())
    assert nominal.draws is None
    run(plain), run(nominal)
    assert torch.equal(plain.phi, nominal.phi) and torch.equal(plain.phidot, nominal.phidot)
    table = ring.rod_mass_table(GEOMETRY, np.ones((2, 3)), plain.model.dtype)
    p = plain.model.kernel_params
    assert np.array_equal(table[0].astype(np.float32), np.float32([p.m_h, p.m_d, p.m_body, p.floor_w]))


# --- each axis ----------------------------------------------------------------------------------------
def test_a_delayed_ring_pulls_the_command_of_the_period_before():
    e = env(RingMismatch(delay_probability=1.0))
    e.step(torch.full((8, 6), 0.3))
    assert torch.all(e.motor_tension == 0)
    e.step(torch.full((8, 6), 0.5))
    assert torch.allclose(e.motor_tension, torch.full_like(e.motor_tension, 0.3 * PARAMS.tension_max_n))


def test_calibration_scales_each_motor_and_the_limit_caps_the_ring():
    gain = env(RingMismatch(tension_gain_frac=0.1), rings=64)
    tension = run(gain, 0.2, steps=1)[0] / (0.2 * PARAMS.tension_max_n)
    assert 0.9 <= float(tension.min()) and float(tension.max()) <= 1.1 and float(tension.std()) > 0.02
    assert torch.allclose(tension, gain.draws.gain)  # per motor, as drawn
    limit = env(RingMismatch(tension_limit_frac=0.1), rings=64)
    full = run(limit, 1.0, steps=1)[0]
    cap = torch.clamp(limit.draws.limit, max=1.0)[:, None] * PARAMS.tension_max_n  # a command never asks for more
    assert torch.allclose(full, cap.expand_as(full))


def test_a_dead_motor_pulls_nothing_and_each_ring_has_its_own():
    e = env(RingMismatch(dead_motor="each"), rings=12)
    tension = run(e, 0.3, steps=5)
    for j in range(12):
        assert torch.all(tension[:, j, j % 6] == 0) and torch.all(tension[:, j, (j + 1) % 6] > 0)
    assert torch.all(e.tension[torch.arange(12), torch.arange(12) % 6] == 0)  # its section gets no tension


def test_a_stuck_motor_holds_what_it_pulled_from_its_moment_on():
    e = env(RingMismatch(stuck_motor="each", stuck_after_s=1.0), rings=6)
    steps = 200
    commands = torch.linspace(0.05, 0.6, steps)
    held = []
    for k in range(steps):
        e.step(torch.full((6, 6), float(commands[k])))
        held.append(e.motor_tension.double().clone())
    held = torch.stack(held)
    at = e.draws.stuck_at_s
    assert torch.all((at >= 1.0) & (at <= GEOMETRY.deploy_time_s))
    for j in range(6):
        k0 = int(math.ceil(float(at[j]) / GEOMETRY.control_dt_s))  # the first step starting at or after it
        motor = held[:, j, j]
        tmax = PARAMS.tension_max_n
        assert torch.allclose(motor[:k0], commands[:k0].double() * tmax)  # until its moment, the command
        assert torch.all(motor[k0:] == motor[k0]) and float(motor[k0]) == pytest.approx(float(commands[k0]) * tmax)
        assert torch.all(held[k0 + 1 :, j, (j + 1) % 6] > motor[k0])  # the others follow the command


def test_encoder_noise_is_what_the_controller_sees_and_not_the_critic():
    mm = RingMismatch(phi_noise_rad=0.001, phidot_noise_rad_s=0.02)
    e = env(mm, rings=256)
    e.step(torch.full((256, 6), 0.3))
    obs = e.get_observations()
    seen = obs["policy"][:, : 2 * 6].reshape(256, 6, 2)
    true = torch.stack([e.phi, e.phidot], dim=-1)
    err = (seen - true).double()
    assert float(err[..., 0].std()) == pytest.approx(0.001, rel=0.1)
    assert float(err[..., 1].std()) == pytest.approx(0.02, rel=0.1)
    assert torch.equal(obs["critic"][:, : 2 * 6].reshape(256, 6, 2), true.float())


def test_each_section_starts_within_its_spread_of_phi0_on_a_closed_ring():
    e = env(RingMismatch(phi0_spread_deg=2.0), rings=32)
    drawn = torch.rad2deg(e.draws.phi0_offset_rad)
    assert float(drawn.abs().max()) <= 2.0 and float(drawn.std()) > 0.8  # U(-2, 2) deg: std 1.15
    start = torch.rad2deg(e.phi.double()) - 10.0  # the nearest closed ring to the drawn angles
    assert float(start.abs().max()) <= 4.0 and float(start.std(dim=1).mean()) > 0.3
    assert float(torch.corrcoef(torch.stack([start.flatten(), drawn.flatten()]))[0, 1]) > 0.5
    d = ring.ring_diagnostics(e.model, e.state, e.control)
    assert float(np.abs(d["closure_x_m"]).max()) < 1e-5 and float(np.abs(d["closure_y_m"]).max()) < 1e-5


def test_a_weaker_damper_brakes_as_less_friction_and_heavier_rods_open_slower():
    damped = env(RingMismatch(damper_frac=0.2), rings=16)
    d = PARAMS.hinge_damper_nms
    expected = damped.friction_true.double() + d * (damped.draws.damper - 1.0)
    assert torch.allclose(damped.friction.double(), expected)
    masses = env(RingMismatch(rod_mass_frac=0.1), rings=16)
    f = masses.draws.mass
    table = torch.as_tensor(ring.rod_mass_table(GEOMETRY, f.numpy(), masses.model.dtype), dtype=torch.float32)
    assert torch.allclose(masses.rod_masses, table)
    run(masses, 0.02, steps=10)  # 0.1 N: all still folding
    heavier = (f[:, 0] + f[:, 1] + f[:, 2]).argsort()
    opened = masses.phi.mean(dim=1)
    assert float(opened[heavier[0]]) > float(opened[heavier[-1]])  # lightest ring ahead of the heaviest


def test_a_reset_draws_the_mismatch_anew_for_the_rings_it_resets_only():
    e = RingDeployEnv(CASE, 8, params=PARAMS, mismatch=RingMismatch(tension_gain_frac=0.1), seed=5, graph_safe=True)
    before = e.draws.gain.clone()
    done = torch.tensor([True, False] * 4)
    e._reset(done)
    assert torch.equal(e.draws.gain[~done], before[~done]) and not torch.equal(e.draws.gain[done], before[done])


# --- the slew limit ---------------------------------------------------------------------------------
def test_a_slew_limited_motor_ramps_to_its_command_and_restarts_from_zero():
    slew = 2.0  # N/s: 0.1 N per 0.05 s step
    limited = RingDeployEnv(
        CASE, 2, params=dataclasses.replace(PARAMS, tension_slew_n_per_s=slew), auto_reset=False, seed=5
    )
    applied = []
    for _ in range(20):
        limited.step(torch.full((2, 6), 0.1))  # 0.5 N commanded
        applied.append(limited.applied_tension.double().clone())
    applied = torch.stack(applied)
    assert torch.allclose(applied[:5, 0, 0], torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5], dtype=torch.float64))
    assert torch.allclose(applied[5:, 0, 0], torch.full((15,), 0.5, dtype=torch.float64))
    limited.restart()
    assert torch.all(limited.applied_tension == 0)
    free = env(mismatch=None, rings=2)
    free.step(torch.full((2, 6), 0.1))
    assert torch.allclose(free.applied_tension.double(), torch.full((2, 6), 0.5, dtype=torch.float64))


def test_the_governor_commands_no_faster_than_a_slew_limited_drive():
    """The governor knows its drive's limit: it commands what the drive can apply, so its estimate
    reads the tension the ring got (told the raw command, it took the ramp for friction)."""
    from envs.controllers.governor import RingGovernor

    params = dataclasses.replace(ring.load_ring(), **DAMPED.design, tension_slew_n_per_s=20.0)  # 24 motors
    governor = RingGovernor(GEOMETRY, params, 4, settings=DAMPED.governor)
    e = RingDeployEnv(CASE, 4, params=params, auto_reset=False, seed=5)
    before = torch.zeros(4, 24, dtype=torch.float64)
    peak = 0.0
    for _ in range(40):
        command = governor(e.get_observations(), e.t_s)
        tension = command.double() * params.tension_max_n
        assert float((tension - before).abs().max()) <= 20.0 * GEOMETRY.control_dt_s + 1e-4
        e.step(command)
        assert torch.allclose(e.applied_tension.double(), tension, atol=1e-4)  # applied as commanded
        before, peak = tension, max(peak, float(tension.max()))
    assert peak >= 2.0  # it ramps up at the limit, 1 N a period, where unlimited it pulls 5 N at once


def test_a_ring_file_and_a_ring_control_design_take_the_slew_limit(tmp_path):
    text = (ring.RING_FILE).read_text().replace("tension_max_n", "tension_slew_n_per_s = 10.0\ntension_max_n")
    path = tmp_path / "ring.toml"
    path.write_text(text)
    assert ring.load_ring(path).tension_slew_n_per_s == 10.0
    with pytest.raises(ConfigError, match="tension_slew_n_per_s must be > 0"):
        path.write_text(text.replace("= 10.0", "= 0.0"))
        ring.load_ring(path)


# --- the evaluation ---------------------------------------------------------------------------------
def six_motor_design(tmp_path):
    """m24-damped.toml with a drive per section on a 6-section ring (quick to run)."""
    path = tmp_path / "m6.toml"
    path.write_text((RING_CONTROL_DIR / "m24-damped.toml").read_text().replace("motors = 24", "motors = 6"))
    return path


def test_truss_eval_reports_every_axis_and_the_worst_motor_of_a_fault(tmp_path, capsys):
    from train.commands import truss_eval

    out = tmp_path / "m.json"
    argv = ["--structure", "ring", "--governor", "--ring-control", str(six_motor_design(tmp_path))]
    argv += ["--sections", "6", "--mismatch", "nominal,calibration,dead-motor", "--draws", "6", "--json", str(out)]
    assert truss_eval.main(argv) == 0
    printed = capsys.readouterr().out
    for axis in ("nominal", "calibration", "dead-motor"):
        assert any(line.strip().startswith(axis) for line in printed.splitlines()), axis
    results = json.loads(out.read_text())["results"]
    assert set(results) == {"nominal", "calibration", "dead-motor"}
    fault = results["dead-motor"]
    assert 0 <= fault["worst_motor"] < 6 and fault["worst_motor_success_share"] <= fault["success_share"]
    for f in results.values():
        assert 0.0 <= f["success_share"] <= f["latched_gently_share"] <= 1.0 and f["worst_latch_shock_j"] >= 0


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--mismatch", "wobble"], "--mismatch: unknown ring axis 'wobble'"),
        (["--mismatch", "delay", "--draws", "0"], "--draws must lie in [1, 100000]"),
        (["--mismatch", "delay", "--mcap", "x.mcap"], "--mcap is not read with --structure ring --mismatch"),
    ],
)
def test_truss_eval_ring_mismatch_refuses_bad_input_in_one_line(tmp_path, capsys, extra, says):
    from train.commands import truss_eval

    argv = ["--structure", "ring", "--governor", "--ring-control", str(six_motor_design(tmp_path))]
    assert truss_eval.main([*argv, "--sections", "6", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1


def test_the_mismatch_file_is_the_shipped_one():
    assert RING_MISMATCH_FILE.name == "ring-mismatch.toml" and RING_MISMATCH_FILE.is_file()
