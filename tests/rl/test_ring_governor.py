"""The model-based ring controller (envs/controllers/governor.py) on rings the symmetric mode describes."""

import dataclasses

import numpy as np
import pytest
import torch

from envs.cases import load_case
from envs.controllers.governor import GovernorSettings, RingGovernor
from envs.evaluate import run_episodes
from envs.ring_env import RingDeployEnv
from kernels import ring
from kernels.geometry import load_section

GEOMETRY = load_section()


def deploy(params, frictions, told: bool):
    env = RingDeployEnv(load_case(3), len(frictions), params=params, friction_nms=list(frictions), auto_reset=False)
    governor = RingGovernor(GEOMETRY, params, len(frictions), friction_nms=frictions if told else None)
    return run_episodes(env, governor, list(frictions), 3, GEOMETRY.deploy_time_s), governor


@pytest.mark.parametrize("motors", [1, 24])
def test_a_lossless_ring_latches_on_time_and_gently_told_or_not(motors):
    params = dataclasses.replace(ring.load_ring(), motors=motors, capstan_mu=0.0)
    for told in (True, False):
        deployments, governor = deploy(params, [0.001, 0.0015], told)
        for d in deployments:
            f = d.figures()
            assert f["latched"] and f["success"], (motors, told, f)
            assert f["latch_velocity_rad_s"] <= 0.1 and abs(f["t_latch_s"] - 10.0) <= 0.5
        if not told:  # the estimate from the ring's own motion
            assert governor.friction_estimate().numpy() == pytest.approx([0.001, 0.0015], rel=0.02)


def test_the_estimate_takes_the_real_cables_drive_apart_from_the_friction():
    # the real mu_p 30 % under and over the design's 0.01: the cable delivers more and less drive
    # than the governor's model; taken for friction, that would put the estimate 10-20 % off
    params = dataclasses.replace(ring.load_ring(), motors=24)
    real_mu = [0.7 * params.capstan_mu, 1.3 * params.capstan_mu]
    env = RingDeployEnv(
        load_case(3), 2, params=params, friction_nms=[0.001, 0.001], capstan_mu=real_mu, auto_reset=False
    )
    governor = RingGovernor(GEOMETRY, params, 2)
    early = []

    def control(obs, t_s):
        if not early and float(torch.as_tensor(t_s).reshape(-1)[0]) >= 1.0:
            early.append(governor.friction_estimate().clone())
        return governor(obs, t_s)

    for d in run_episodes(env, control, [0.001, 0.001], 3, GEOMETRY.deploy_time_s):
        assert d.figures()["success"], d.figures()
    assert early[0].numpy() == pytest.approx([0.001, 0.001], rel=0.03)  # one second in
    drive_scale, friction = governor.estimates().numpy().T
    assert friction == pytest.approx([0.001, 0.001], rel=0.02)
    assert drive_scale[0] > 1.0 > drive_scale[1]


def test_below_the_limit_friction_it_is_late_not_hard():
    # at 0.0006 N m s no pull-only deployment latches gently by 10.5 s (truss-limit: 11.0 s)
    params = dataclasses.replace(ring.load_ring(), capstan_mu=0.0)
    (d,), _ = deploy(params, [0.0006], told=True)
    f = d.figures()
    assert f["latched"] and f["t_latch_s"] > 11.0 and f["latch_velocity_rad_s"] <= 0.1


def test_hinge_dampers_let_the_least_friction_latch_gently_on_time():
    # at 0.0005 N m s no pull-only deployment latches gently by 10.5 s (truss-limit: 13.05 s);
    # a damper of 0.0003 N m s at every hinge brakes as 0.0008 would, and the governor, told the
    # hinges' friction (the damper is the design's) or estimating what brakes them, latches on time
    params = dataclasses.replace(ring.load_ring(), motors=24, capstan_mu=0.0, hinge_damper_nms=0.0003)
    for told in (True, False):
        (d,), governor = deploy(params, [0.0005], told)
        f = d.figures()
        assert f["success"], (told, f)
        assert governor.friction_estimate().numpy() == pytest.approx([0.0008], rel=0.02)
    undamped = dataclasses.replace(params, hinge_damper_nms=0.0)
    (d,), _ = deploy(undamped, [0.0005], told=True)
    assert d.figures()["latched"] and d.figures()["t_latch_s"] > 12.0


def test_a_drive_per_section_holds_the_hinges_scatter_together():
    # +-10 % per hinge: under one tension the sections drift apart; the lag term keeps them within 0.1 s
    params = dataclasses.replace(ring.load_ring(), motors=24, capstan_mu=0.0)
    hinge = ring.friction_scatter_nms([0.0015] * 2, params.sections, 0.1, np.random.default_rng(3))
    env = RingDeployEnv(load_case(3), 2, params=params, friction_nms=hinge, auto_reset=False)
    governor = RingGovernor(GEOMETRY, params, 2, friction_nms=[0.0015, 0.0015])
    for d in run_episodes(env, governor, [0.0015] * 2, 3, GEOMETRY.deploy_time_s):
        f = d.figures()
        assert f["success"] and f["latch_time_spread_s"] < 0.1, f


def test_a_cable_over_several_sections_holds_back_for_the_one_running_ahead():
    # two motors, 12 sections a cable, +-10 % per hinge: driving the cable's mean, the sections
    # that run ahead of it latch hard; with the section guard (and the margin and lead of
    # assets/ring-control/m2-governor.toml) every section latches gently and on time
    from envs.ring_control import RING_CONTROL_DIR, load_ring_control

    control = load_ring_control(RING_CONTROL_DIR / "m2-governor.toml")
    params = dataclasses.replace(ring.load_ring(), **control.design)
    assert params.num_motors == 2 and control.governor.section_guard
    frictions = [0.001] * 4
    hinge = ring.friction_scatter_nms(frictions, params.sections, 0.1, np.random.default_rng(5))
    worst = {}
    for name, settings in (("mean", GovernorSettings()), ("guarded", control.governor)):
        env = RingDeployEnv(load_case(3), 4, params=params, friction_nms=hinge, auto_reset=False)
        governor = RingGovernor(GEOMETRY, params, 4, settings)
        deployments = run_episodes(env, governor, frictions, 3, GEOMETRY.deploy_time_s)
        figures = [d.figures() for d in deployments]
        assert all(f["latched"] for f in figures), name
        worst[name] = max(f["latch_velocity_rad_s"] for f in figures)
        if name == "guarded":
            assert all(f["success"] for f in figures), figures
    assert worst["mean"] > 0.1 >= worst["guarded"], worst


def test_its_commands_are_motor_commands():
    params = dataclasses.replace(ring.load_ring(), motors=4)
    governor = RingGovernor(GEOMETRY, params, 3)
    env = RingDeployEnv(load_case(3), 3, params=params, auto_reset=False)
    a = governor(env.get_observations(), env.t_s)
    assert a.shape == (3, 4) and torch.all((a >= 0) & (a <= 1))
    assert np.isfinite(a.numpy()).all()


@pytest.mark.parametrize(
    "field, bad",
    [("v_end_rad_s", 0.0), ("gain", 3.0), ("friction_margin", 1.0), ("differential", -0.1), ("sync_n_per_rad", -1.0)]
    + [("prior_nms", 0.0), ("prior_weight", 0.0), ("drive_prior_weight", 0.0)]
    + [("section_guard", 1), ("lead_s", -0.1), ("lead_s", 6.0)],
)
def test_bad_settings_are_refused(field, bad):
    with pytest.raises(ValueError, match=field):
        GovernorSettings(**{field: bad})
