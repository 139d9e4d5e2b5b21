"""The ring VecEnv (envs.ring_env), a section policy on the ring (truss-eval --structure ring),
ring fine-tuning (truss-train --structure ring), the ring's MCAP logs, and bad input; on 6 sections."""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
import warp as wp
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from tensordict import TensorDict

from envs.cases import load_case
from envs.rewards import cost3, latch_penalty
from envs.ring_env import (
    RingCritic,
    RingDeployEnv,
    RingPolicyExport,
    RingSectionActor,
    load_section_checkpoint,
    ring_actor_kwargs,
    ring_features,
)
from kernels import ring
from kernels.configfile import ConfigError
from kernels.geometry import load_section
from kernels.ring import motor_groups, section_factors
from train.commands import truss_eval, truss_train
from train.commands import truss_rollout as rollout
from train.policy_io import load_policy
from train.structures.ring_eval import evaluate_ring, section_controller

N = 6
GEOMETRY = load_section()
PARAMS = dataclasses.replace(ring.load_ring(), sections=N)
CASE = load_case(3)


def read_messages(path):
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def scene_lines(scene):
    (entity,) = scene.entities
    return np.array([[p.x, p.y, p.z] for p in entity.lines[0].points]).reshape(-1, 2, 3)


def assert_ring_closes(lines, n):
    """The last section's right ends are vertical 0's (rod 0) ends."""
    last = 7 * (n - 1)
    np.testing.assert_allclose(lines[last + 2, 1], lines[0, 1], atol=1e-6)  # top_right -> top of vertical 0
    np.testing.assert_allclose(lines[last + 4, 1], lines[0, 0], atol=1e-6)  # bottom_right -> its bottom
    np.testing.assert_allclose(lines[last + 6, 1], lines[0, 1], atol=1e-6)  # diagonal_upper -> its top


def one_error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


# --- the VecEnv ---------------------------------------------------------------------------------
def test_observations_actions_and_zero_copy_state():
    env = RingDeployEnv(CASE, 3, params=PARAMS)
    obs = env.get_observations()
    assert obs["policy"].shape == (3, 2 * N) and obs["critic"].shape == (3, 2 * N + 1)
    np.testing.assert_allclose(obs["policy"][0, 0::2].numpy(), math.radians(10), rtol=1e-6)  # phi_k
    np.testing.assert_array_equal(obs["policy"][0, 1::2].numpy(), 0.0)  # phidot_k
    assert env.num_actions == 1 and env.max_episode_length == 300
    env.step(torch.tensor([[-0.5], [0.3], [7.0]]))
    np.testing.assert_allclose(env.command[:, 0].numpy(), [0.0, 0.3, 1.0], rtol=1e-6)
    assert env.phi.data_ptr() == wp.to_torch(env.state.phi_rad).data_ptr()
    assert env.motor_tension.data_ptr() == wp.to_torch(env.control.tension_n).data_ptr()
    np.testing.assert_array_equal(env.phi.numpy(), env.state.phi_rad.numpy())
    obs = env.get_observations()
    np.testing.assert_array_equal(obs["policy"][:, 0::2].numpy(), env.phi.numpy())
    assert obs["critic"][0, -1] == pytest.approx(0.05 / 15.0)
    assert (env.phi[0] == env.phi[0, 0]).all(), "no tension: the ring stays regular"
    assert env.phi[2].max() > env.phi[1].max() > env.phi[0].max()  # the section at the motor opens


def test_the_env_gives_the_kernel_the_motor_tension_rounded_as_the_kernel_did():
    for dtype in (wp.float32, wp.float64):
        env = RingDeployEnv(CASE, 3, params=dataclasses.replace(PARAMS, motors=2), dtype=dtype)
        env.step(torch.tensor([[-0.5, 0.3], [0.1234567, 7.0], [1.0, 0.7]]))
        expected = ring.tension_from_command(env.command.numpy(), PARAMS.tension_max_n, dtype)
        assert env.motor_tension.dtype == env.command.dtype
        np.testing.assert_array_equal(env.motor_tension.numpy(), expected)
        np.testing.assert_array_equal(env.motor_tension[:, 1].numpy() > 0, True)


def test_two_motor_layout_takes_two_commands():
    env = RingDeployEnv(CASE, 2, params=dataclasses.replace(PARAMS, motor_layout="two"))
    assert env.num_actions == 2 and env.get_observations()["policy"].shape == (2, 2 * N)
    env.step(torch.tensor([[0.2, 0.0], [0.0, 0.2]]))
    # each motor drives its half: the other half's first pulley sees no tension
    assert env.tension[0, 0] > 0 and env.tension[0, N // 2] == 0
    assert env.tension[1, 0] == 0 and env.tension[1, N // 2] > 0


def test_reward_is_the_section_cost_per_section_averaged():
    env = RingDeployEnv(CASE, 2, params=PARAMS, friction_nms=[0.001, 0.0005])
    for _ in range(20):
        env.step(torch.full((2, 1), 0.2))
    was = env.hinge_mode == ring.MODE_LATCHED
    _, reward, _, _ = env.step(torch.full((2, 1), 0.2))
    latched = env.hinge_mode == ring.MODE_LATCHED
    g, r = GEOMETRY, CASE.reward
    t = torch.full((2, 1), 21 * 0.05)
    u_n = env.tension * PARAMS.pulley_radius_m / g.u_max_nm
    expected = cost3(
        t_s=t,
        latched=latched,
        u_n=u_n,
        phi=env.phi,
        phidot=env.phidot,
        phi0_rad=env.phi0,
        deploy_time_s=10.0,
        phi_d_rad=g.phi_latch_rad,
        q1=torch.tensor(r["q1"]),
        q2=torch.tensor(r["q2"]),
        r1=torch.tensor(r["r1"]),
        r2=torch.tensor(r["r2"]),
        t_switch_s=r["t_switch_s"],
        constant=r["constant"],
    )
    expected = expected + latch_penalty(latched & ~was, env.v_latch, r["latch_velocity_weight"])
    torch.testing.assert_close(reward, expected.mean(-1) * r["scale"])
    worst = RingDeployEnv(CASE, 1, params=PARAMS, reduce="min")
    _, rw, _, _ = worst.step(torch.full((1, 1), 0.2))
    assert rw.shape == (1,)


def test_episodes_time_out_reset_inside_step_and_log_the_sections():
    env = RingDeployEnv(CASE, 2, params=PARAMS, friction_nms=[0.001, 0.0015])
    action = torch.full((2, 1), 0.04)
    for _ in range(299):
        _, _, dones, extras = env.step(action)
        assert not dones.any() and not extras["log"]
    obs, reward, dones, extras = env.step(action)
    assert dones.all() and extras["time_outs"].all()
    log = extras["log"]
    assert set(log) >= {
        "/deploy/latched",
        "/deploy/success",
        "/deploy/latch_time_s",
        "/ring/sections_latched",
        "/ring/latch_time_spread_s",
        "/ring/latch_velocity_spread_rad_s",
        "/ring/worst_latch_velocity_rad_s",
        "/ring/worst_timing_error_s",
        "/ring/worst_section",
    }
    assert 0 <= float(log["/ring/latch_time_spread_s"]) < 15 and 0 <= float(log["/ring/worst_section"]) < N
    np.testing.assert_allclose(obs["policy"][:, 0::2].numpy(), math.radians(10), rtol=1e-6)
    assert (env.episode_length_buf == 0).all() and (env.hinge_mode == 0).all() and (env.t_latch == -1).all()


def test_desync_spreads_the_phases_and_state_dict_continues_exactly():
    env = RingDeployEnv(CASE, 64, params=PARAMS, desync=True, seed=3)
    action = torch.full((64, 1), 0.05)
    for _ in range(300):
        env.step(action)
    assert len(np.unique(env.episode_length_buf.numpy())) > 40, "after one episode the rings sit at many phases"
    saved = env.state_dict()
    a = [env.step(action)[1] for _ in range(5)]
    env.load_state_dict(saved)
    b = [env.step(action)[1] for _ in range(5)]
    torch.testing.assert_close(torch.stack(a), torch.stack(b), rtol=0, atol=0)


def test_with_terminal_ends_a_full_ring_episode_ends_done_and_only_cut_ones_time_out():
    env = RingDeployEnv(CASE, 64, params=PARAMS, desync=True, seed=3, episode_end="terminal")
    limit = env.episode_limit.clone()
    assert (limit < 300).any()
    action = torch.full((64, 1), 0.05)
    seen = torch.zeros(64, dtype=torch.bool)
    for _ in range(300):
        _, _, dones, extras = env.step(action)
        new = dones.bool() & ~seen
        assert torch.equal(extras["time_outs"][new], (limit < 300)[new])
        seen |= new
    assert seen.all()
    default = RingDeployEnv(CASE, 4, params=PARAMS)  # every end a time-out
    for _ in range(299):
        default.step(torch.full((4, 1), 0.05))
    assert default.step(torch.full((4, 1), 0.05))[3]["time_outs"].all()


def test_ring_features_pick_the_slowest_free_section():
    phi = torch.tensor([[math.pi, 1.0, 0.5, 2.0, math.pi, 1.5], [math.pi] * 6])
    phidot = torch.tensor([[0.0, 0.1, 0.2, 0.3, 0.0, 0.5], [0.0] * 6])
    groups = torch.as_tensor(motor_groups(PARAMS))
    factors = torch.as_tensor(section_factors(PARAMS), dtype=torch.float32)
    feats, f_j, j = ring_features(phi, phidot, groups, factors, math.pi)
    assert j[0, 0] == 2 and f_j[0, 0] == factors[2]
    np.testing.assert_allclose(feats[0, 0].numpy(), [0.5, 0.2, 1.25, 0.275, 2.0, 0.3], rtol=1e-6)
    np.testing.assert_allclose(feats[1, 0].numpy(), [math.pi, 0.0] * 3, rtol=1e-6)  # all latched: at rest
    two = torch.as_tensor(motor_groups(dataclasses.replace(PARAMS, motor_layout="two")))
    _, _, j2 = ring_features(phi, phidot, two, factors, math.pi)
    assert j2[0].tolist() == [2, 5]


# --- a section policy on the ring ---------------------------------------------------------------
@pytest.fixture(scope="module")
def section_run(tmp_path_factory):
    """A section policy from a 2-iteration truss-train --case 3 (a real export, not a good policy)."""
    out = tmp_path_factory.mktemp("section") / "case3"
    argv = [
        "--case",
        "3",
        "--num-envs",
        "16",
        "--iterations",
        "2",
        "--steps-per-env",
        "8",
        "--seed",
        "2",
        "--out",
        str(out),
        "--quiet",
    ]
    assert truss_train.main(argv) == 0
    return out


@pytest.fixture(scope="module")
def ring_eval(section_run, tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    argv = [
        "--structure",
        "ring",
        "--sections",
        str(N),
        "--policy",
        str(section_run / "exported" / "policy.pt"),
        "--friction-nms",
        "0.0008,0.0012",
        "--json",
        str(d / "eval.json"),
        "--plots",
        str(d / "plots"),
        "--mcap",
        str(d / "eval.mcap"),
        "--mcap-envs",
        "0,1",
    ]
    assert truss_eval.main(argv) == 0
    return d, json.loads((d / "eval.json").read_text())


def test_section_policy_on_the_ring_reports_every_section(ring_eval, capsys):
    d, result = ring_eval
    assert result["structure"] == "ring" and result["sections"] == N and result["policy_kind"] == "section"
    assert [x["friction_nms"] for x in result["deployments"]] == [0.0008, 0.0012]
    for dep in result["deployments"]:
        per = dep["per_section"]
        assert len(per["t_latch_s"]) == len(per["latch_velocity_rad_s"]) == len(per["latch_group"]) == N
        t = [x for x in per["t_latch_s"] if x is not None]
        v = [x for x in per["latch_velocity_rad_s"] if x is not None]
        assert dep["sections_latched"] == len(t) > 0
        assert dep["latch_time_spread_s"] == pytest.approx(max(t) - min(t))
        assert dep["latch_velocity_rad_s"] == pytest.approx(max(v))
        assert per["latch_velocity_rad_s"][dep["worst_section"]] == pytest.approx(max(v))
        assert dep["t_latch_s"] == pytest.approx(max(t)) and dep["first_latch_s"] == pytest.approx(min(t))
    assert sorted(p.name for p in (d / "plots").iterdir()) == ["ring_latch_per_section.png", "ring_phi_sections.png"]
    assert (d / "plots" / "ring_phi_sections.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_section_policy_sees_the_slowest_section_and_commands_its_torque(section_run):
    """The command is T / T_max with T = u / (r_p f_j), u the exported policy's torque at the
    slowest free section j."""
    policy, meta = load_policy(section_run / "exported" / "policy.pt")
    control = section_controller(policy, meta, GEOMETRY, PARAMS)
    phi = torch.tensor([[1.0, 0.7, math.pi, 2.0, 0.9, 1.2]])
    phidot = torch.tensor([[0.1, 0.3, 0.0, 0.2, 0.4, 0.1]])
    obs = TensorDict({"policy": torch.stack([phi, phidot], -1).reshape(1, -1)}, batch_size=[1])
    with torch.no_grad():
        a = float(policy(torch.tensor([[0.7, 0.3]]))[0, 0])
    f = section_factors(PARAMS)[1]
    expected = min(meta["u_max_nm"] * min(max(a, 0), 1) / (PARAMS.pulley_radius_m * f), PARAMS.tension_max_n)
    assert float(control(obs, torch.zeros(1))[0, 0]) == pytest.approx(expected / PARAMS.tension_max_n, rel=1e-6)


def test_ring_eval_mcap_round_trip_and_the_ring_closes(ring_eval):
    d, result = ring_eval
    msgs = read_messages(d / "eval.mcap")
    assert {"/tf", "/latch", "/env0/scene", "/env1/scene", "/env0/state", "/env1/state"} <= set(msgs)
    for env, dep in enumerate(result["deployments"]):
        states = [m for _, m in msgs[f"/env{env}/state"]]
        assert len(states) == 301 and len(states[-1].phi_rad) == N
        assert states[-1].sections_latched == dep["sections_latched"]
        np.testing.assert_allclose(states[-1].phi_rad, dep["per_section"]["final_phi_rad"], rtol=0, atol=0)
        for k in (0, 150, 300):
            scene = msgs[f"/env{env}/scene"][k][1]
            lines = scene_lines(scene)
            expected = ring.ring_rod_endpoints(
                GEOMETRY, PARAMS, np.array(states[k].phi_rad), np.array(states[k].base_pos_m)
            )
            np.testing.assert_allclose(lines, expected, atol=1e-12)
            assert_ring_closes(lines, N)
        events = {m.section: m for _, m in msgs["/latch"] if m.env == env}
        for s, t in enumerate(dep["per_section"]["t_latch_s"]):
            assert (s in events) == (t is not None)
            if t is not None:
                assert events[s].t_latch_s == pytest.approx(t, abs=1e-6)


# --- fine-tuning on the ring -------------------------------------------------------------------
@pytest.fixture(scope="module")
def ring_run(section_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("ring") / "ring6"
    argv = [
        "--structure",
        "ring",
        "--sections",
        str(N),
        "--case",
        "3",
        "--num-envs",
        "8",
        "--iterations",
        "2",
        "--steps-per-env",
        "8",
        "--init-from",
        str(section_run / "model_best.pt"),
        "--out",
        str(out),
        "--quiet",
    ]
    assert truss_train.main(argv) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_ring_actor_from_a_section_checkpoint_commands_what_the_section_policy_does(section_run, ring_run):
    """Before fine-tuning, the ring actor is the section policy under truss-eval's map: the same
    commands to the bit, so the same deployment."""
    _, summary = ring_run
    assert summary["init_kind"] == "section"
    policy, meta = load_policy(section_run / "exported" / "policy.pt")
    env = RingDeployEnv(CASE, 4, params=PARAMS)
    kw = ring_actor_kwargs(GEOMETRY, PARAMS)
    obs = env.get_observations()
    actor = RingSectionActor(
        obs, {"actor": ["policy"]}, "actor", 1, **kw, **{k: v for k, v in CASE.actor.items() if v is not None}
    )
    critic = RingCritic(
        obs,
        {"critic": ["critic"]},
        "critic",
        1,
        **kw,
        hidden_dims=[20, 14, 10],
        activation="tanh",
        obs_normalization=True,
    )
    assert (
        load_section_checkpoint(actor, critic, torch.load(section_run / "model_best.pt", weights_only=False))
        == "section"
    )
    gen = torch.Generator().manual_seed(0)
    phi = 0.1 + 3.0 * torch.rand(256, N, generator=gen)
    phi[::3, 2] = math.pi
    x = torch.stack([phi, torch.rand(256, N, generator=gen)], -1).reshape(256, -1)
    td = TensorDict({"policy": x}, batch_size=[256])
    expected = section_controller(policy, meta, GEOMETRY, PARAMS)(td, torch.zeros(256))
    with torch.no_grad():
        assert torch.equal(actor(td), expected)
        assert torch.equal(torch.jit.script(RingPolicyExport(actor))(x), expected)
        sample = actor(td, stochastic_output=True)
    assert sample.shape == (256, 1)
    section_eval = evaluate_ring(section_controller(policy, meta, GEOMETRY, PARAMS), CASE, [0.001], GEOMETRY, PARAMS)
    assert summary["initial_evaluation"]["deployments"][0]["t_latch_s"] == section_eval[0].figures()["t_latch_s"]


def test_ring_run_exports_a_ring_policy_that_truss_eval_runs(ring_run, section_run, tmp_path, capsys):
    out, summary = ring_run
    meta = json.loads((out / "exported" / "policy.json").read_text())
    assert meta["structure"] == "ring" and meta["sections"] == N and meta["motor_layout"] == "one"
    assert meta["input_shape"] == [None, 2 * N] and meta["inputs"][:2] == ["phi_0_rad", "phidot_0_rad_s"]
    assert summary["structure"] == "ring" and summary["iterations"] == 2
    assert {"model_best.pt", "checkpoint_latest.pt", "history.csv", "run.json"} <= {p.name for p in out.iterdir()}
    js = tmp_path / "cmp.json"
    argv = [
        "--structure",
        "ring",
        "--sections",
        str(N),
        "--policy",
        str(section_run / "exported" / "policy.pt"),
        "--ring-policy",
        str(out / "exported" / "policy.pt"),
        "--friction-nms",
        "0.001",
        "--json",
        str(js),
    ]
    assert truss_eval.main(argv) == 0
    text = capsys.readouterr().out
    assert "worst v: policy -> ring policy" in text and "ring-trained" in text
    doc = json.loads(js.read_text())
    assert doc["ring_policy"]["kind"] == "ring" and len(doc["ring_policy"]["deployments"]) == 1
    # the exported ring policy deploys as the run's own evaluation of its best policy
    best = summary["test"]["deployments"][0]
    assert doc["ring_policy"]["deployments"][0]["t_latch_s"] == pytest.approx(best["t_latch_s"], abs=1e-6)


# --- truss-rollout --structure ring --mcap ------------------------------------------------------
def test_ring_rollout_streams_to_mcap_and_keeps_its_csv(tmp_path, capsys):
    schedule = tmp_path / "tension.csv"
    schedule.write_text("t_s,tension_n\n0,0.3\n1.0,0.15\n2.5,0\n")
    base = ["--structure", "ring", "--sections", str(N), "--tension-csv", str(schedule)]
    assert rollout.main(base + ["--out", str(tmp_path / "plain.csv")]) == 0
    assert rollout.main(base + ["--out", str(tmp_path / "logged.csv"), "--mcap", str(tmp_path / "r.mcap")]) == 0
    assert (tmp_path / "plain.csv").read_text() == (tmp_path / "logged.csv").read_text()
    data = np.genfromtxt(tmp_path / "logged.csv", delimiter=",", names=True)
    msgs = read_messages(tmp_path / "r.mcap")
    states = [m for _, m in msgs["/env0/state"]]
    assert len(states) == len(data) == 51
    for k in (0, 25, 50):
        np.testing.assert_allclose(states[k].phi_rad, [data[f"phi_{s}_rad"][k] for s in range(N)], rtol=1e-8)
        lines = scene_lines(msgs["/env0/scene"][k][1])
        assert_ring_closes(lines, N)
    assert list(states[10].motor_command) == [pytest.approx(0.3 / PARAMS.tension_max_n)]
    assert "mcap: " in capsys.readouterr().out


# --- bad input ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv,message",
    [
        (["--sections", "2"], "--sections must lie in [3, 256], got 2"),
        (["--motor-layout", "three"], "--motor-layout must be one of one, two, got 'three'"),
        (["--motor-layout", "two", "--sections", "7"], "even number of sections, got 7"),
        (["--structure", "torus"], "--structure must be section or ring, got 'torus'"),
        (["--structure", "section", "--sections", "6"], "--sections applies to --structure ring only"),
        (["--structure", "section", "--ring-control", "assets/ring-control/m4-capstan.toml"], "--ring-control applies"),
    ],
)
def test_truss_train_ring_refuses_bad_input(tmp_path, capsys, argv, message):
    base = ["--case", "3", "--num-envs", "4", "--iterations", "1", "--out", str(tmp_path / "run")]
    if "--structure" not in argv:
        argv = ["--structure", "ring"] + argv
    assert truss_train.main(base + argv) == 2
    assert message in one_error_line(capsys)
    assert not (tmp_path / "run").exists()


def test_truss_eval_ring_refuses_bad_input(section_run, ring_run, tmp_path, capsys):
    section = str(section_run / "exported" / "policy.pt")
    outputs = ["--json", str(tmp_path / "e.json"), "--mcap", str(tmp_path / "e.mcap")]
    assert truss_eval.main(["--structure", "ring", "--sections", "2", "--policy", section] + outputs) == 2
    assert "--sections must lie in [3, 256], got 2" in one_error_line(capsys)
    ring_policy = str(ring_run[0] / "exported" / "policy.pt")
    assert truss_eval.main(["--structure", "ring", "--sections", "8", "--policy", ring_policy] + outputs) == 2
    assert "--sections 8 does not match --policy's ring of 6 sections" in one_error_line(capsys)
    # a ring policy.json naming a motor layout the ring does not have
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "policy.pt").write_bytes((ring_run[0] / "exported" / "policy.pt").read_bytes())
    meta = json.loads((ring_run[0] / "exported" / "policy.json").read_text())
    (bad / "policy.json").write_text(json.dumps({**meta, "motor_layout": "three"}))
    bad_argv = ["--structure", "ring", "--sections", "6", "--policy", str(bad / "policy.pt")] + outputs
    assert truss_eval.main(bad_argv) == 2
    assert "unknown motor layout 'three'" in one_error_line(capsys)
    (bad / "policy.json").write_text(json.dumps({"inputs": ["phi_rad"], "u_max_nm": 0.002}))
    assert truss_eval.main(bad_argv) == 2
    assert "policy.json inputs must be" in one_error_line(capsys)
    assert not (tmp_path / "e.json").exists() and not (tmp_path / "e.mcap").exists()


def test_negative_tension_is_refused(tmp_path, capsys):
    schedule = tmp_path / "tension.csv"
    schedule.write_text("t_s,tension_n\n0,0.3\n1.0,-0.1\n2,0\n")
    argv = [
        "--structure",
        "ring",
        "--sections",
        str(N),
        "--tension-csv",
        str(schedule),
        "--out",
        str(tmp_path / "o.csv"),
        "--mcap",
        str(tmp_path / "o.mcap"),
    ]
    assert rollout.main(argv) == 2
    assert "line 3: tension_n must be >= 0 (a cable can only pull), got -0.1" in one_error_line(capsys)
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "o.mcap").exists()
    with pytest.raises(ConfigError, match="tension_max_n must be finite and > 0, got -5.0"):
        RingDeployEnv(CASE, 1, params=dataclasses.replace(PARAMS, tension_max_n=-5.0))


def test_env_refuses_bad_arguments():
    with pytest.raises(ConfigError, match="sections must be an integer >= 3, got 2"):
        RingDeployEnv(CASE, 1, params=dataclasses.replace(PARAMS, sections=2))
    with pytest.raises(ConfigError, match="motor_layout must be one of one, two, got 'three'"):
        RingDeployEnv(CASE, 1, params=dataclasses.replace(PARAMS, motor_layout="three"))
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 0"):
        RingDeployEnv(CASE, 0, params=PARAMS)
    with pytest.raises(ValueError, match="reduce must be one of mean, min, got 'max'"):
        RingDeployEnv(CASE, 1, params=PARAMS, reduce="max")
