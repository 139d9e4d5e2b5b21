"""The section VecEnv against rsl-rl's contract and the rewards of docs/model.md section 3.3."""

import dataclasses
import math

import numpy as np
import pytest
import torch
import warp as wp

from envs.actor import expected_clipped
from envs.cases import load_case, load_case_file
from envs.rewards import cost3, parabolic_reference
from envs.section_env import SectionDeployEnv
from kernels.configfile import ASSETS_DIR


def test_observation_groups_and_action_clipping():
    env = SectionDeployEnv(load_case(3), 4)
    obs = env.get_observations()
    assert obs["policy"].shape == (4, 2) and obs["critic"].shape == (4, 3)
    np.testing.assert_allclose(obs["policy"][0].numpy(), [math.radians(10), 0.0], rtol=1e-6)
    env.step(torch.tensor([[-0.5], [0.3], [1.0], [7.0]]))
    np.testing.assert_allclose(env.torque.numpy(), [0.0, 0.0006, 0.002, 0.002], rtol=1e-6)
    assert env.get_observations()["critic"][0, 2] == pytest.approx(0.05 / 15.0)


def test_under_a_curriculum_the_critic_alone_sees_each_envs_friction():
    env = SectionDeployEnv(load_case(3), 4, friction_nms=[0.0005, 0.001, 0.0012, 0.0015], critic_friction=True)
    obs = env.get_observations()
    assert obs["policy"].shape == (4, 2)
    torch.testing.assert_close(obs["critic"][:, 3], torch.tensor([0.5, 1.0, 1.2, 1.5]))
    env.set_friction_range(0.0007, 0.0007)
    env._reset(torch.tensor([True, False, False, False]))  # a reset draws a new friction ...
    torch.testing.assert_close(env.get_observations()["critic"][:, 3], torch.tensor([0.7, 1.0, 1.2, 1.5]))
    assert SectionDeployEnv(load_case(3), 4).get_observations()["critic"].shape == (4, 3)  # ... off by default


def test_episodes_time_out_after_15_s_and_reset_inside_step():
    env = SectionDeployEnv(load_case(3), 3)
    action = torch.full((3, 1), 0.15)
    for k in range(299):
        _, _, dones, extras = env.step(action)
        assert not dones.any() and not extras["time_outs"].any()
    obs, _, dones, extras = env.step(action)
    assert dones.all() and extras["time_outs"].all()
    assert set(extras["log"]) >= {"/deploy/latched", "/deploy/success", "/deploy/latch_time_s"}
    # the returned observation already belongs to the new episode
    np.testing.assert_allclose(obs["policy"][:, 0].numpy(), math.radians(10), rtol=1e-6)
    assert (env.episode_length_buf == 0).all() and (env.latched_i32 == 0).all()


def test_state_is_a_zero_copy_view_of_the_kernel_arrays():
    env = SectionDeployEnv(load_case(3), 2)
    assert env.phi.data_ptr() == wp.to_torch(env.state.phi_rad).data_ptr()
    env.step(torch.full((2, 1), 1.0))
    assert env.phi[0].item() == env.state.phi_rad.numpy()[0]


def test_a_stalled_env_pays_the_latch_penalty_at_the_unlatched_velocity():
    """With a latch penalty -w v^2, a policy that never latches must not be better off than one
    that latches hard: the case's unlatched_velocity_rad_s charges it at the episode's end."""
    plain = load_case_file(ASSETS_DIR / "curriculum" / "case3-robust.toml")
    w, v_u = plain.reward["latch_velocity_weight"], 1.0
    assert w > 0 and plain.reward["unlatched_velocity_rad_s"] == 0  # off unless a case sets it
    case = dataclasses.replace(plain, reward={**plain.reward, "unlatched_velocity_rad_s": v_u})
    rewards = []
    for c in (case, plain):
        env = SectionDeployEnv(c, 2, friction_nms=[0.001, 0.001])
        for _ in range(env.max_episode_length):
            _, r, done, _ = env.step(torch.zeros(2, 1))  # no torque: the section never latches
        rewards.append(r / env.reward_scale)
        assert done.all()
    torch.testing.assert_close(rewards[0] - rewards[1], torch.full((2,), -w * v_u**2))


def test_cost3_reward_matches_the_printed_formula_and_the_variant():
    t = torch.tensor([2.0, 9.0, 11.0])
    phi = torch.tensor([1.0, 3.0, 3.1])
    phidot = torch.tensor([0.4, 0.2, 0.1])
    u_n = torch.tensor([0.2, 0.1, 0.05])
    latched = torch.tensor([False, False, False])
    args = dict(
        deploy_time_s=10.0,
        phi_d_rad=math.pi,
        phi0_rad=torch.full((3,), math.radians(10)),
        q1=torch.tensor([1.0, 1.0]),
        q2=torch.tensor([1.0, 8.0]),
        r1=torch.tensor(1.0),
        r2=torch.tensor(1.0),
        t_switch_s=8.0,
    )
    phi_ref, phidot_ref = parabolic_reference(t, args["phi0_rad"], math.pi, 10.0)
    q_phidot = torch.tensor([1.0, 8.0, 8.0])
    expected = 1 - (phi - phi_ref) ** 2 - q_phidot * (phidot - phidot_ref) ** 2 - u_n**2
    got = cost3(t_s=t, latched=latched, u_n=u_n, phi=phi, phidot=phidot, constant="one", **args)
    torch.testing.assert_close(got, expected)
    # the variant: +1 becomes -1 while late (t = 11 s, not latched)
    got = cost3(t_s=t, latched=latched, u_n=u_n, phi=phi, phidot=phidot, constant="indicator", **args)
    torch.testing.assert_close(got, expected - torch.tensor([0.0, 0.0, 2.0]))
    assert phidot_ref[2] == 0 and phi_ref[2] == pytest.approx(math.pi)


def test_desynchronized_first_episodes_spread_the_phases():
    env = SectionDeployEnv(load_case(3), 512, desync=True, seed=3)
    for _ in range(300):
        env.step(torch.full((512, 1), 0.1))
    t = env.episode_length_buf.numpy()
    assert len(np.unique(t)) > 200, "after one episode the envs sit at many different phases"


def test_with_terminal_ends_only_a_cut_first_episode_is_a_time_out_that_ppo_bootstraps():
    """With episode_end="terminal" a full 15 s episode is over (the critic sees t): it ends done,
    not timed out, and only the desynchronized first episodes, cut short, are time-outs; with
    "time_out" (the default) every end is one."""
    for episode_end in ("terminal", "time_out"):
        env = SectionDeployEnv(load_case(3), 64, desync=True, seed=3, episode_end=episode_end)
        first_limit = env.episode_limit.clone()
        ended_at = torch.full((64,), -1)
        timed_out = torch.zeros(64, dtype=torch.bool)
        for k in range(1, 2 * 300 + 1):
            _, _, dones, extras = env.step(torch.full((64, 1), 0.1))
            assert (extras["time_outs"] <= dones.bool()).all(), "a time-out is an episode's end"
            if k > first_limit.max():  # every env is in a full episode now
                full_end = dones.bool()
                want = full_end if episode_end == "time_out" else torch.zeros_like(full_end)
                assert torch.equal(extras["time_outs"], want)
            first = (ended_at < 0) & dones.bool()
            ended_at[first] = k
            timed_out[first] = extras["time_outs"][first]
        assert torch.equal(ended_at, first_limit), "each first episode ends at its drawn length"
        cut = first_limit < 300
        assert cut.any()
        want = torch.ones(64, dtype=torch.bool) if episode_end == "time_out" else cut
        assert torch.equal(timed_out, want), episode_end
    with pytest.raises(ValueError, match="episode_end must be one of time_out, terminal, got 'never'"):
        SectionDeployEnv(load_case(3), 4, episode_end="never")


def test_expected_clipped_command_is_the_mean_applied_command():
    mean = torch.tensor([-0.1, 0.0, 0.03, 0.5, 0.99, 1.3])
    std = torch.tensor([0.05, 0.1, 0.1, 0.01, 0.1, 0.2])
    samples = torch.randn(400_000, 6, generator=torch.Generator().manual_seed(0)) * std + mean
    torch.testing.assert_close(expected_clipped(mean, std), samples.clamp(0, 1).mean(0), atol=1e-3, rtol=0)
    assert expected_clipped(torch.tensor(0.5), torch.tensor(1e-6)) == pytest.approx(0.5)


def test_bad_env_count_is_refused():
    for n in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="num_envs"):
            SectionDeployEnv(load_case(3), n)
