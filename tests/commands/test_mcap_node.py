"""MCAP logs read by the JavaScript stack Foxglove itself uses, independently of the Python writer.

tests/node/read_mcap.mjs reads a log with @mcap/core (the indexed reader and the streaming
reader) and decodes every message with protobufjs from the FileDescriptorSet stored in the file;
its JSON summary (topics, messages, latch events, metadata, the attached Foxglove layout) must
agree with what the project wrote and what Python reads back (mcap, mcap-protobuf-support,
train.commands.truss_mcap). The packages are pinned in tests/node/package-lock.json
and installed once per clone into tests/node/node_modules (`npm ci`, needs the network the first
time); the tests skip, saying why, without node and npm or without the network.
"""

import fcntl
import hashlib
import json
import re
import shutil
import subprocess
import warnings
from pathlib import Path

import pytest
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from train.commands import truss_eval
from train.commands import truss_rollout as rollout
from train.mcap import reader
from train.mcap.layout import ATTACHMENT_NAME, MEDIA_TYPE, METADATA_NAME, layout_path

NODE_DIR = Path(__file__).resolve().parents[1] / "node"
SCRIPT = NODE_DIR / "read_mcap.mjs"
MODULES = NODE_DIR / "node_modules"
STAMP = MODULES / ".truss-lock-sha256"  # the lockfile the folder was installed from
NETWORK_ERRORS = re.compile(r"ENOTFOUND|EAI_AGAIN|ECONNREFUSED|ECONNRESET|ETIMEDOUT|ENETUNREACH|EHOSTUNREACH|network")
FRICTIONS = [0.0005, 0.001, 0.0015]
COMMAND = 0.12  # a constant policy: envs 0 and 1 latch, env 2 does not
SECTIONS = 6


def node_version():
    out = subprocess.run(["node", "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    match = re.match(r"v(\d+)\.", out)
    return int(match.group(1)) if match else 0


@pytest.fixture(scope="session")
def node_reader():
    """The reader script, with its pinned packages installed (once per clone: the lockfile's hash
    stamps the install; a changed lockfile installs again)."""
    for tool in ("node", "npm"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} not found on PATH: the Foxglove-side MCAP check needs Node.js >= 18 and npm")
    if node_version() < 18:
        pytest.skip(f"node {node_version()} is older than 18, which @mcap/core needs")
    lock = hashlib.sha256((NODE_DIR / "package-lock.json").read_bytes()).hexdigest()
    with open(NODE_DIR / ".npm-install.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # two test runs in one clone install once
        if not (STAMP.is_file() and STAMP.read_text() == lock):
            try:
                done = subprocess.run(
                    ["npm", "ci", "--no-audit", "--no-fund", "--ignore-scripts", "--loglevel=error"],
                    cwd=NODE_DIR,
                    capture_output=True,
                    text=True,
                    timeout=600,
                )
            except subprocess.TimeoutExpired:
                pytest.skip("npm ci took over 10 minutes (no network?): the Foxglove-side MCAP check is not run")
            if done.returncode != 0:
                lines = (done.stdout + done.stderr).strip().splitlines()
                network = [ln for ln in lines if NETWORK_ERRORS.search(ln)]
                if network:
                    pytest.skip(f"npm ci could not reach the registry: {network[0].strip()}")
                pytest.fail(f"npm ci failed in {NODE_DIR}: {' | '.join(lines[-5:])}")
            STAMP.write_text(lock)
    return read_with_node


def read_with_node(path):
    """(exit status, the script's JSON summary or None, stderr)."""
    done = subprocess.run(["node", str(SCRIPT), str(path)], capture_output=True, text=True, timeout=120)
    return done.returncode, json.loads(done.stdout) if done.returncode == 0 else None, done.stderr


# --- the logs, written by the project's commands ---------------------------------------------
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


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """{name: (path, logged env ids)}: a section rollout, a 6-section ring rollout, an evaluation."""
    tmp = tmp_path_factory.mktemp("node-mcap")
    torque, tension = tmp / "torque.csv", tmp / "tension.csv"
    torque.write_text("t_s,torque_nm\n0,0.002\n1,0.0005\n8,0\n")
    tension.write_text("t_s,tension_n\n0,0.3\n4,0\n")  # all six sections latch by t = 2.1 s
    section, ring, evaluation = tmp / "section.mcap", tmp / "ring.mcap", tmp / "eval.mcap"
    assert rollout.main(["--torque-csv", str(torque), "--out", str(tmp / "s.csv"), "--mcap", str(section)]) == 0
    ring_argv = ["--structure", "ring", "--sections", str(SECTIONS), "--tension-csv", str(tension)]
    assert rollout.main([*ring_argv, "--out", str(tmp / "r.csv"), "--mcap", str(ring)]) == 0
    policy = write_policy(tmp / "policy")
    eval_argv = ["--policy", str(policy), "--friction-nms", ",".join(map(str, FRICTIONS))]
    assert truss_eval.main([*eval_argv, "--mcap", str(evaluation), "--mcap-envs", "0,2"]) == 0
    return {"section": (section, [0]), "ring": (ring, [0]), "eval": (evaluation, [0, 2])}


# --- what Python reads back ------------------------------------------------------------------
def as_dict(msg):
    """A decoded message as protobufjs's toObject(defaults) gives it: every field, repeated ones as
    lists, a proto3 `optional` left out where unset."""
    out = {}
    for f in msg.DESCRIPTOR.fields:
        if f.has_presence and not msg.HasField(f.name):
            continue
        value = getattr(msg, f.name)
        repeated = (
            f.is_repeated if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED
        )  # older protobuf: label only
        out[f.name] = list(value) if repeated else value
    return out


def python_topics(path):
    """{topic: (schema name, count, first log time, last log time)} and the /latch events, read
    with mcap and mcap-protobuf-support."""
    topics, latch = {}, []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            name, count, first, _ = topics.get(channel.topic, (schema.name, 0, message.log_time, None))
            topics[channel.topic] = (name, count + 1, first, message.log_time)
            if channel.topic == "/latch":
                latch.append({"log_time_ns": str(message.log_time), **as_dict(decoded)})
    latch.sort(key=lambda e: (int(e["log_time_ns"]), e["env"], e["section"]))
    return topics, latch


@pytest.fixture(scope="module")
def summaries(node_reader, logs):
    """{name: (node summary, mcap_tool's LogContents, python_topics)}."""
    out = {}
    for name, (path, _) in logs.items():
        rc, summary, err = node_reader(path)
        assert rc == 0, err
        out[name] = (summary, reader.read_log(path), python_topics(path))
    return out


LOGS = ["section", "ring", "eval"]


@pytest.mark.parametrize("name", LOGS)
def test_indexed_and_streaming_readers_agree(summaries, name):
    node, _, _ = summaries[name]
    assert node["indexed"]["topics"], "messages read"
    assert node["indexed"] == node["stream"]


@pytest.mark.parametrize("name", LOGS)
def test_topics_counts_and_times_are_pythons(summaries, name):
    node, log, (topics, _) = summaries[name]
    got = node["indexed"]["topics"]
    assert {t: (c["schema"], c["count"]) for t, c in got.items()} == {t: (s, n) for t, s, n in log.channels}
    assert {
        t: (c["schema"], c["count"], int(c["first_log_time_ns"]), int(c["last_log_time_ns"])) for t, c in got.items()
    } == topics
    assert all(c["schema_encoding"] == c["message_encoding"] == "protobuf" for c in got.values())
    stats = node["statistics"]
    assert {t: int(n) for t, n in stats["channel_message_counts"].items()} == {t: c["count"] for t, c in got.items()}
    assert (int(stats["message_start_time_ns"]), int(stats["message_end_time_ns"])) == (log.start_ns, log.end_ns)
    assert int(stats["message_count"]) == log.message_count and stats["chunk_count"] == log.chunks


@pytest.mark.parametrize("name", LOGS)
def test_last_state_of_every_env_is_pythons(summaries, logs, name):
    node, log, _ = summaries[name]
    _, envs = logs[name]
    assert sorted(log.states) == envs
    for env in envs:
        topic = node["indexed"]["topics"][f"/env{env}/state"]
        last = log.states[env][-1]
        assert topic["steps_contiguous"] and topic["count"] == len(log.states[env])
        assert topic["last"] == as_dict(last)
        assert topic["last"]["phi_rad"] == (list(last.phi_rad) if name == "ring" else last.phi_rad)
    if name == "eval":  # a policy's rollout: the proto3 optional reward is there
        assert node["indexed"]["topics"]["/env0/state"]["last"]["reward"] == log.states[0][-1].reward
    else:
        assert "reward" not in node["indexed"]["topics"]["/env0/state"]["last"], "an open-loop rollout has no reward"


@pytest.mark.parametrize("name", LOGS)
def test_latch_events_are_pythons(summaries, name):
    node, log, (_, latch) = summaries[name]
    events = node["indexed"]["latch"]
    assert events == latch  # doubles through JSON: shortest round-trip digits, the same float
    expected = {"section": 1, "ring": SECTIONS, "eval": 1}[name]  # eval: env 2 does not latch
    assert len(events) == expected
    recomputed = {(r["env"], r["section"]): r for r in reader.recompute_latches(log) if r["latched"]}
    assert set(recomputed) == {(e["env"], e["section"]) for e in events}
    for e in events:  # the float64 and float32 states are stored exactly: the re-run gives the same latch
        r = recomputed[(e["env"], e["section"])]
        assert (e["t_latch_s"], e["latch_velocity_rad_s"]) == (r["t_latch_s"], r["latch_velocity_rad_s"])
        assert int(e["log_time_ns"]) == round(e["t_latch_s"] * 1e9)


@pytest.mark.parametrize("name", LOGS)
def test_scene_and_transforms_decode_as_foxglove_draws_them(summaries, logs, name):
    node, _, _ = summaries[name]
    _, envs = logs[name]
    topics = node["indexed"]["topics"]
    rods = 7 * SECTIONS if name == "ring" else 8
    for env in envs:
        scene = topics[f"/env{env}/scene"]
        assert scene["stamp_mismatches"] == 0
        assert scene["last"] == [
            {"id": scene["last"][0]["id"], "frame_id": f"env{env}", "cylinders": rods, "line_points": [2 * rods]}
        ]
    assert topics["/tf"]["stamp_mismatches"] == 0
    assert [(t["parent_frame_id"], t["child_frame_id"]) for t in topics["/tf"]["last"]] == [
        ("world", f"env{e}") for e in envs
    ]


@pytest.mark.parametrize("name", LOGS)
def test_metadata_records_are_pythons(summaries, name):
    node, log, _ = summaries[name]
    meta = node["indexed"]["metadata"]
    assert meta == log.metadata
    assert {"config", "friction", "envs", "versions"} <= set(meta)
    assert meta["config"]["structure"] == ("ring" if name == "ring" else "section")
    if name == "eval":
        assert {"policy", "case"} <= set(meta) and meta["config"]["command"] == "truss-eval"


@pytest.mark.parametrize("name", LOGS)
def test_attached_layout_is_the_shipped_file(summaries, name):
    """Both readers find the Foxglove layout the log names, byte for byte the shipped file."""
    node, log, _ = summaries[name]
    structure = "ring" if name == "ring" else "section"
    shipped = layout_path(structure).read_bytes()
    assert node["indexed"]["attachments"] == [
        {
            "name": ATTACHMENT_NAME,
            "media_type": MEDIA_TYPE,
            "log_time_ns": "0",
            "create_time_ns": "0",
            "size": len(shipped),
            "sha256": hashlib.sha256(shipped).hexdigest(),
            "json": json.loads(shipped),
        }
    ]
    assert node["stream"]["attachments"] == node["indexed"]["attachments"]
    assert node["statistics"]["attachment_count"] == 1
    assert node["indexed"]["metadata"][METADATA_NAME] == {
        "layout": f"assets/foxglove/{structure}.json",
        "attachment": ATTACHMENT_NAME,
        "sha256": hashlib.sha256(shipped).hexdigest(),
    }
    assert log.attachments == [(ATTACHMENT_NAME, MEDIA_TYPE, len(shipped))]


def test_a_cut_file_fails_in_one_line(node_reader, logs, tmp_path):
    good = logs["section"][0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good[: len(good) // 2])
    rc, summary, err = node_reader(cut)
    lines = err.strip().splitlines()
    assert rc == 1 and summary is None and len(lines) == 1 and lines[0].startswith(f"error: {cut}: "), err
