"""MCAP logs (train.mcap, truss-mcap): what is logged, that it reads back, and what it costs the run.

A log is read back here with mcap's own reader and every message is decoded with the schema stored
in the file (mcap-protobuf-support's decoder), not with the writer's classes.
"""

import json
import signal
import struct
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

from envs.cases import load_case
from envs.evaluate import evaluate
from envs.frames import ring_frame
from kernels.geometry import load_section
from kernels.section import ROD_NAMES, rod_endpoints
from train.commands import truss_eval
from train.commands import truss_mcap as mcap_tool
from train.commands import truss_rollout as rollout
from train.mcap import reader
from train.mcap.logger import SECTION_SPACING_M, RingLogger, SectionLogger
from train.policy_io import file_sha256
from train.structures import section as section_mod

REPO = Path(__file__).resolve().parents[2]
FRICTIONS = [0.0005, 0.001, 0.0015]
COMMAND = 0.12  # a constant policy: latches at 7.3 s and 12.2 s at the two lower frictions, not at the third


def constant_policy(obs, t_s):
    return torch.full((obs["policy"].shape[0], 1), COMMAND)


def read_messages(path):
    """{topic: [(log_time_ns, decoded message)]} in log-time order, every message decoded."""
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert decoded is not None
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def read_metadata(path):
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def scene_rods(scene):
    """(rods from the LINE_LIST: (R, 2, 3), rods from the cylinders: (R, 2, 3) up to direction)."""
    (entity,) = scene.entities
    pts = np.array([[p.x, p.y, p.z] for p in entity.lines[0].points]).reshape(-1, 2, 3)
    cyl = []
    for c in entity.cylinders:
        q = c.pose.orientation
        x, y, z, w = q.x, q.y, q.z, q.w
        axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])  # R @ e_z
        centre = np.array([c.pose.position.x, c.pose.position.y, c.pose.position.z])
        cyl.append([centre - 0.5 * c.size.z * axis, centre + 0.5 * c.size.z * axis])
    return pts, np.array(cyl)


def same_rods(a, b, atol):
    """Equal rod by rod, each up to the order of its two ends."""
    straight = np.abs(a - b).max(axis=(-1, -2))
    flipped = np.abs(a - b[:, ::-1]).max(axis=(-1, -2))
    return np.minimum(straight, flipped).max() <= atol


@pytest.fixture(scope="module")
def geometry():
    return load_section()


@pytest.fixture(scope="module")
def section_log(tmp_path_factory, geometry):
    """An open-loop section rollout (latches at 6.3 s), logged as it runs."""
    path = tmp_path_factory.mktemp("mcap") / "rollout.mcap"
    torque = np.full(geometry.episode_steps, 0.0005)
    logger = SectionLogger(path, geometry, [0], [0.001], {"command": "test"})
    try:
        result = section_mod.rollout_section(torque, 0.001, geometry=geometry, on_step=logger.on_step)
    finally:
        logger.close()
    return path, result, torque


@pytest.fixture(scope="module")
def eval_log(tmp_path_factory, geometry):
    """A deterministic evaluation at three frictions, envs 0 and 2 logged."""
    path = tmp_path_factory.mktemp("mcap") / "eval.mcap"
    logger = SectionLogger(path, geometry, [0, 2], FRICTIONS, {"command": "test"}, sim_dtype="float32")
    try:
        deployments = evaluate(constant_policy, load_case(3), FRICTIONS, on_step=logger.on_step)
    finally:
        logger.close()
    return path, deployments


# --- what a log holds ----------------------------------------------------------------------
def test_rollout_log_holds_every_step_as_state_scene_and_frames(section_log, geometry):
    path, result, torque = section_log
    msgs = read_messages(path)
    steps = len(result["t_s"])
    assert {t: len(m) for t, m in msgs.items()} == {
        "/tf": steps,
        "/env0/scene": steps,
        "/env0/state": steps,
        "/latch": 1,
    }
    times = np.array([t for t, _ in msgs["/env0/state"]])
    np.testing.assert_array_equal(times, np.round(result["t_s"] * 1e9).astype(np.int64))  # sim time, ns
    states = [m for _, m in msgs["/env0/state"]]
    np.testing.assert_array_equal([s.phi_rad for s in states], result["phi_rad"])
    np.testing.assert_array_equal([s.phidot_rad_s for s in states], result["phidot_rad_s"])
    np.testing.assert_array_equal([s.latched for s in states], result["latched"])
    # the torque of the step that ends at the message's time; none at t = 0
    np.testing.assert_array_equal([s.torque_nm for s in states], np.concatenate([[0.0], torque]))
    assert [s.step for s in states] == list(range(steps))
    assert all(not s.HasField("reward") for s in states), "an open-loop rollout has no reward"
    transforms = msgs["/tf"][0][1].transforms
    assert [(t.parent_frame_id, t.child_frame_id) for t in transforms] == [("world", "env0")]


def test_latch_event_and_the_recomputed_latch_equal_the_rollouts(section_log):
    path, result, _ = section_log
    ((_, event),) = read_messages(path)["/latch"]
    assert event.t_latch_s == result["t_latch_s"] and event.latch_velocity_rad_s == result["phidot_latch_rad_s"]
    (row,) = reader.recompute_latches(reader.read_log(path))  # from /env0/state alone
    assert row["t_latch_s"] == result["t_latch_s"]
    assert row["latch_velocity_rad_s"] == result["phidot_latch_rad_s"]


def test_scene_rods_are_the_kernels_rod_endpoints(section_log, geometry):
    path, result, _ = section_log
    scenes = read_messages(path)["/env0/scene"]
    for k in (0, 40, 125, 126, len(scenes) - 1):
        t_ns, scene = scenes[k]
        lines, cylinders = scene_rods(scene)
        expected = rod_endpoints(geometry, result["phi_rad"][k])
        assert lines.shape == (len(ROD_NAMES), 2, 3)
        np.testing.assert_allclose(lines, expected, rtol=0, atol=1e-15)
        assert same_rods(cylinders, expected, atol=1e-12)
        entity = scene.entities[0]
        assert entity.frame_id == "env0" and entity.timestamp.ToNanoseconds() == t_ns


def test_evaluation_log_recomputes_the_evaluators_latches(eval_log):
    path, deployments = eval_log
    msgs = read_messages(path)
    assert set(msgs) == {"/tf", "/latch", "/env0/scene", "/env0/state", "/env2/scene", "/env2/state"}
    for env in (0, 2):
        d = deployments[env]
        states = [m for _, m in msgs[f"/env{env}/state"]]
        np.testing.assert_array_equal([s.phi_rad for s in states], d.phi_rad[:, 0])
        np.testing.assert_array_equal([s.reward for s in states[1:]], d.reward)
        np.testing.assert_array_equal([s.torque_nm for s in states[1:]], d.command[:, 0])
        assert {s.friction_nms for s in states} == {FRICTIONS[env]}
    rows = {r["env"]: r for r in reader.recompute_latches(reader.read_log(path))}
    assert deployments[0].latched[0] and not deployments[2].latched[0]
    # the float32 state is stored exactly: re-running the latch step gives the evaluator's own figures
    assert rows[0]["t_latch_s"] == deployments[0].t_latch_s[0]
    assert rows[0]["latch_velocity_rad_s"] == deployments[0].latch_velocity_rad_s[0]
    assert not rows[2]["latched"]
    ((_, event),) = msgs["/latch"]
    assert (event.env, event.t_latch_s, event.latch_velocity_rad_s) == (
        0,
        deployments[0].t_latch_s[0],
        deployments[0].latch_velocity_rad_s[0],
    )
    offsets = [t.translation.x for t in msgs["/tf"][0][1].transforms]
    assert offsets == [0.0, SECTION_SPACING_M], "logged envs stand side by side"


def test_metadata_records(eval_log):
    meta = read_metadata(eval_log[0])
    assert {"config", "friction", "envs", "versions"} <= set(meta)
    assert meta["config"]["structure"] == "section" and meta["config"]["sim_dtype"] == "float32"
    assert json.loads(meta["config"]["geometry"])["horizontal_half_m"] == pytest.approx(0.2889)
    assert float(meta["friction"]["env2"]) == FRICTIONS[2] and "env1" not in meta["friction"]
    assert meta["versions"]["mcap"] and meta["versions"]["foxglove-schemas-protobuf"]


def test_logging_does_not_change_the_simulation(section_log, eval_log, geometry):
    _, logged, torque = section_log
    plain = section_mod.rollout_section(torque, 0.001, geometry=geometry)
    for key in ("phi_rad", "phidot_rad_s", "latched"):
        np.testing.assert_array_equal(plain[key], logged[key])
    assert (plain["t_latch_s"], plain["phidot_latch_rad_s"]) == (logged["t_latch_s"], logged["phidot_latch_rad_s"])
    _, logged_eval = eval_log
    for a, b in zip(evaluate(constant_policy, load_case(3), FRICTIONS), logged_eval):
        np.testing.assert_array_equal(a.phi_rad, b.phi_rad)
        np.testing.assert_array_equal(a.command, b.command)
        assert section_mod.record(a) == pytest.approx(section_mod.record(b), nan_ok=True)


# --- the commands --------------------------------------------------------------------------
def write_policy(folder: Path) -> Path:
    class Constant(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.command = COMMAND

        def forward(self, obs):
            return torch.full((obs.shape[0], 1), self.command)

    folder.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # TorchScript is what truss-eval loads, deprecated or not
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(Constant()).save(str(folder / "policy.pt"))
    (folder / "policy.json").write_text(json.dumps({"case": 3, "inputs": ["phi_rad", "phidot_rad_s"]}))
    return folder / "policy.pt"


def test_truss_eval_streams_the_chosen_envs(tmp_path, capsys):
    policy = write_policy(tmp_path / "policy")
    out = tmp_path / "eval.mcap"
    argv = [
        "--policy",
        str(policy),
        "--friction-nms",
        ",".join(map(str, FRICTIONS)),
        "--mcap",
        str(out),
        "--mcap-envs",
        "1,0",
        "--json",
        str(tmp_path / "eval.json"),
    ]
    assert truss_eval.main(argv) == 0
    reported = json.loads((tmp_path / "eval.json").read_text())["deployments"]
    rows = {r["env"]: r for r in reader.recompute_latches(reader.read_log(out))}
    assert set(rows) == {0, 1}
    for env in (0, 1):
        assert rows[env]["t_latch_s"] == reported[env]["t_latch_s"]
        assert rows[env]["latch_velocity_rad_s"] == reported[env]["latch_velocity_rad_s"]
    meta = read_metadata(out)
    assert meta["policy"]["sha256"] == file_sha256(policy)
    assert meta["config"]["command"] == "truss-eval" and meta["config"]["seed"] == "0"
    assert json.loads(meta["case"]["case"])["number"] == 3


def test_truss_rollout_streams_env_0(tmp_path, capsys):
    inp = tmp_path / "in.csv"
    inp.write_text("t_s,torque_nm\n0,0.002\n1,0.0005\n8,0\n")
    out, log = tmp_path / "out.csv", tmp_path / "out.mcap"
    assert rollout.main(["--torque-csv", str(inp), "--out", str(out), "--mcap", str(log)]) == 0
    printed = capsys.readouterr().out
    (row,) = reader.recompute_latches(reader.read_log(log))
    assert f"latch time {row['t_latch_s']:.4f} s, latch velocity {row['latch_velocity_rad_s']:.5f} rad/s" in printed
    assert read_metadata(log)["config"]["torque_csv"] == str(inp)


BAD_ROLLOUT = {
    "env out of range": (["--mcap-envs", "0,5,9"], "--mcap-envs index 5 out of range"),
    "env not an integer": (["--mcap-envs", "0,x"], "--mcap-envs must be comma-separated integers"),
    "env fraction": (["--mcap-envs", "0.5"], "--mcap-envs must be comma-separated integers"),
    "env repeated": (["--mcap-envs", "0,0"], "--mcap-envs lists env 0 twice"),
    "no directory": (["--mcap", "{tmp}/missing/out.mcap"], "--mcap directory does not exist"),
    "a directory": (["--mcap", "{tmp}"], "--mcap path is a directory"),
}


@pytest.mark.parametrize("case", list(BAD_ROLLOUT))
def test_bad_mcap_input_fails_before_simulating(tmp_path, capsys, monkeypatch, case):
    extra, message = BAD_ROLLOUT[case]
    extra = [a.replace("{tmp}", str(tmp_path)) for a in extra]
    if "--mcap" not in extra:
        extra += ["--mcap", str(tmp_path / "out.mcap")]
    monkeypatch.setattr(section_mod, "rollout_section", lambda *a, **k: pytest.fail("simulated despite bad input"))
    inp = tmp_path / "in.csv"
    inp.write_text("t_s,torque_nm\n0,0.001\n1,0\n")
    assert rollout.main(["--torque-csv", str(inp), "--out", str(tmp_path / "out.csv"), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert list(tmp_path.iterdir()) == [inp], "no output, not even a partial file"


def test_truss_eval_refuses_envs_it_does_not_have(tmp_path, capsys, monkeypatch):
    import envs.evaluate

    policy = write_policy(tmp_path / "policy")
    monkeypatch.setattr(envs.evaluate, "evaluate", lambda *a, **k: pytest.fail("simulated despite bad input"))
    out = tmp_path / "eval.mcap"
    argv = [
        "--policy",
        str(policy),
        "--friction-nms",
        "0.0005,0.001,0.0015",
        "--mcap",
        str(out),
        "--mcap-envs",
        "0,5,9",
    ]
    assert truss_eval.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: --mcap-envs index 5 out of range: 3 env(s), one per friction, indices 0..2"], err
    assert not out.exists()


def test_logger_refuses_bad_envs_without_creating_the_file(tmp_path, geometry):
    with pytest.raises(ValueError, match="env index 3 out of range"):
        SectionLogger(tmp_path / "x.mcap", geometry, [0, 3], FRICTIONS)
    with pytest.raises(ValueError, match="primitives"):
        SectionLogger(tmp_path / "x.mcap", geometry, [0], FRICTIONS, primitives=("spheres",))
    assert list(tmp_path.iterdir()) == []


# --- interrupted runs ----------------------------------------------------------------------
def start_long_rollout(tmp_path):
    """truss-rollout over an hour of torque table (72k control steps, far longer than the test waits)."""
    inp = tmp_path / "long.csv"
    inp.write_text("t_s,torque_nm\n0,0.0001\n3600,0\n")
    log = tmp_path / "long.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "train.commands.truss_rollout",
            "--torque-csv",
            str(inp),
            "--out",
            str(tmp_path / "long.csv.out"),
            "--mcap",
            str(log),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    # the first flush comes after step 0, the next ones every second: wait for a few of them
    while not (log.exists() and log.stat().st_size > 200_000):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the rollout ended or stalled before logging: {proc.communicate()}")
        time.sleep(0.05)
    return proc, log


def assert_contiguous_states(states):
    steps = [s.step for s in states]
    assert steps == list(range(len(steps))) and len(steps) > 100
    np.testing.assert_allclose([s.t_s for s in states], np.arange(len(steps)) * 0.05, rtol=0, atol=1e-9)


def test_sigint_mid_run_closes_a_complete_log(tmp_path):
    proc, log = start_long_rollout(tmp_path)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "interrupted"
    assert not (tmp_path / "long.csv.out").exists(), "no half-written CSV"
    with open(log, "rb") as f:
        summary = make_reader(f).get_summary()  # the footer and summary section are there
    counts = {c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()}
    msgs = read_messages(log)
    states = [m for _, m in msgs["/env0/state"]]
    assert_contiguous_states(states)
    assert counts["/env0/state"] == counts["/env0/scene"] == counts["/tf"] == len(states)


def test_killed_run_leaves_every_flushed_chunk_readable(tmp_path, capsys):
    proc, log = start_long_rollout(tmp_path)
    proc.kill()
    proc.communicate(timeout=60)
    states = []
    with open(log, "rb") as f:
        decode = None
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if channel.topic == "/env0/state":
                    decode = decode or DecoderFactory().decoder_for(channel.message_encoding, schema)
                    states.append(decode(message.data))
        except (McapError, struct.error):
            pass  # the cut: a record begun but not finished
    assert_contiguous_states(states)
    assert mcap_tool.main(["summary", str(log)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "truncated MCAP file" in err[0] and "are readable" in err[0], err


# --- truss-mcap summary --------------------------------------------------------------------
def test_summary_prints_channels_duration_and_latches(section_log, eval_log, capsys):
    path, result, _ = section_log
    assert mcap_tool.main(["summary", str(path)]) == 0
    out = capsys.readouterr().out
    assert "904 messages on 4 channels" in out and "duration 15.000 s" in out
    lines = [ln.split() for ln in out.splitlines()]
    assert ["/env0/state", "truss.SectionState", "301"] in lines and ["/latch", "truss.LatchEvent", "1"] in lines
    assert (
        f"env 0: latch time {result['t_latch_s']:.6f} s, latch velocity "
        f"{result['phidot_latch_rad_s']:.6f} rad/s (step 126)"
    ) in out
    path, deployments = eval_log
    assert mcap_tool.main(["summary", str(path)]) == 0
    out = capsys.readouterr().out
    assert f"env 0: latch time {deployments[0].t_latch_s[0]:.6f} s" in out
    assert f"env 2: not latched by t = 15.000 s (phi = {deployments[2].phi_rad[-1, 0]:.6f} rad)" in out


def test_summary_refuses_bad_files_in_one_line(tmp_path, section_log, capsys):
    from mcap.writer import Writer

    good = section_log[0].read_bytes()
    (tmp_path / "text.mcap").write_text("hello\n")
    (tmp_path / "cut.mcap").write_bytes(good[: len(good) // 2])
    (tmp_path / "empty.mcap").write_bytes(b"")
    with open(tmp_path / "foreign.mcap", "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    cases = {
        "missing.mcap": "file not found",
        "text.mcap": "not an MCAP file",
        "empty.mcap": "not an MCAP file",
        "cut.mcap": "truncated MCAP file",
        "foreign.mcap": "not a truss-deploy log",
        ".": "not a file",
    }
    for name, message in cases.items():
        assert mcap_tool.main(["summary", str(tmp_path / name)]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], (name, err)


# --- the ring ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ring_log(tmp_path_factory, geometry):
    """Two floating 24-section rings under a constant motor command (float64), both logged."""
    ring = pytest.importorskip("kernels.ring")
    params = ring.load_ring()
    frictions = [0.0008, 0.0012]
    path = tmp_path_factory.mktemp("mcap") / "ring.mcap"
    model = ring.make_ring_model(geometry, params, 2, frictions, dtype=ring.wp.float64)
    state, control = ring.make_ring_state(model), ring.make_ring_control(model)
    control.tension_n.fill_(float(ring.tension_from_command(0.3, params.tension_max_n)))
    logger = RingLogger(path, geometry, params, [0, 1], frictions, {"command": "test"})
    states = []
    try:
        logger.on_step(ring_frame(0, 0.0, state, control))
        states.append((state.phi_rad.numpy().copy(), state.base_pos_m.numpy().copy()))
        for k in range(1, 81):
            ring.ring_step(model, state, control)
            logger.on_step(ring_frame(k, k * geometry.control_dt_s, state, control))
            states.append((state.phi_rad.numpy().copy(), state.base_pos_m.numpy().copy()))
    finally:
        logger.close()
    return path, ring, params, state, states


def test_ring_scene_is_the_closed_ring(ring_log, geometry):
    path, ring, params, _, states = ring_log
    n = params.sections
    msgs = read_messages(path)
    for env in (0, 1):
        for k in (0, 20, 80):
            lines, cylinders = scene_rods(msgs[f"/env{env}/scene"][k][1])
            phi, p0 = states[k][0][env], states[k][1][env]
            expected = ring.ring_rod_endpoints(geometry, params, phi, p0)
            np.testing.assert_allclose(lines, expected, rtol=0, atol=1e-15)
            assert same_rods(cylinders, expected, atol=1e-12)
            # the last section's right ends are vertical 0 (rod 0): the ring closes in the log
            last = 7 * (n - 1)
            np.testing.assert_allclose(lines[last + 2, 1], lines[0, 1], atol=1e-9)  # top_right -> top of vertical 0
            np.testing.assert_allclose(lines[last + 4, 1], lines[0, 0], atol=1e-9)  # bottom_right -> its bottom
            np.testing.assert_allclose(lines[last + 6, 1], lines[0, 1], atol=1e-9)  # diagonal_upper -> its top
    state_msg = msgs["/env1/state"][80][1]
    np.testing.assert_array_equal(state_msg.phi_rad, states[80][0][1])
    assert len(state_msg.tension_n) == n and list(state_msg.motor_command) == [0.3]


def test_ring_latches_recomputed_from_the_state_series(ring_log):
    path, ring, params, state, _ = ring_log
    t_latch, v_latch, group = state.t_latch_s.numpy(), state.phidot_latch_rad_s.numpy(), state.latch_group.numpy()
    latched = state.hinge_mode.numpy() == ring.MODE_LATCHED
    assert latched.sum() > params.sections, "most sections latch in this run"
    rows = reader.recompute_latches(reader.read_log(path))
    assert len(rows) == 2 * params.sections
    for r in rows:
        e, s = r["env"], r["section"]
        assert r["latched"] == latched[e, s]
        if r["latched"]:  # float64 stored exactly: the re-run step gives the simulator's own figures
            assert (r["t_latch_s"], r["latch_velocity_rad_s"], r["group"]) == (
                t_latch[e, s],
                v_latch[e, s],
                group[e, s],
            )
    events = {(m.env, m.section): m for _, m in read_messages(path)["/latch"]}
    assert set(events) == {(int(e), int(s)) for e, s in zip(*np.nonzero(latched))}
    for (e, s), m in events.items():
        assert (m.t_latch_s, m.latch_velocity_rad_s, m.group) == (t_latch[e, s], v_latch[e, s], group[e, s])
