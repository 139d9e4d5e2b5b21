"""The Foxglove layouts shipped with the logs (assets/foxglove/section.json, ring.json) and the logs
that carry them (train/mcap/layout.py).

A layout is a file Foxglove's "Import from file" takes: `configById` (panel id "Type!name" ->
its settings), `layout` (the mosaic tree of those ids), `globalVariables`, `userNodes`,
`playbackConfig`. A panel whose topic or message path does not exist in the log shows nothing
and says nothing, so every topic and every message path of every panel is checked here against
logs the commands write: its topic must be a channel of the log, and each of its fields must be
a field of that topic's schema as stored in the file (the FileDescriptorSet of the channel's
schema record, not the writer's classes). The paths are then evaluated on the logged messages,
as Foxglove's message-path syntax selects values: `.field`, `[i]` (nothing where i is past the
end), `[a:b]` / `[:]` (a slice).
"""

import hashlib
import json
import re
import warnings
from pathlib import Path

import pytest
import torch
from google.protobuf import descriptor_pb2, descriptor_pool
from google.protobuf.descriptor import FieldDescriptor
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from train.commands import truss_eval
from train.commands import truss_mcap as mcap_tool
from train.commands import truss_rollout as rollout
from train.mcap.layout import ATTACHMENT_NAME, LAYOUT_DIR, METADATA_NAME

REPO = Path(__file__).resolve().parents[2]
LAYOUTS = {"section": LAYOUT_DIR / "section.json", "ring": LAYOUT_DIR / "ring.json"}
SECTIONS = 24  # assets/ring.toml: the default ring
TOP_KEYS = {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"}
PANEL_TYPES = {"3D", "Plot", "RawMessages", "StateTransitions", "Table"}  # Foxglove's panel type ids
STATE = "/env0/state"
LOG_NAMES = ["section rollout", "section eval", "ring rollout", "ring rollout N=6", "ring eval"]


# --- the logs, written by the commands --------------------------------------------------------
def write_policy(folder: Path) -> Path:
    """A constant-command TorchScript policy for case 3 (it latches at both frictions below)."""

    class Constant(torch.nn.Module):
        def forward(self, obs):
            return torch.full((obs.shape[0], 1), 0.12)

    folder.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # TorchScript is what truss-eval loads, deprecated or not
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(Constant()).save(str(folder / "policy.pt"))
    (folder / "policy.json").write_text(json.dumps({"case": 3, "inputs": ["phi_rad", "phidot_rad_s"]}))
    return folder / "policy.pt"


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """{name: (structure, path)}: a log of each command and structure, as a user writes them."""
    tmp = tmp_path_factory.mktemp("foxglove")
    tension = tmp / "tension.csv"
    tension.write_text("t_s,tension_n\n0,0.3\n12,0\n")
    out = {name: (name.split()[0], tmp / f"{name.replace(' ', '-')}.mcap") for name in LOG_NAMES}
    baseline = REPO / "assets" / "baselines" / "open_loop_nominal.csv"
    argv = ["--torque-csv", str(baseline), "--friction-nms", "0.001", "--out", str(tmp / "s.csv")]
    assert rollout.main([*argv, "--mcap", str(out["section rollout"][1])]) == 0
    policy = write_policy(tmp / "policy")
    argv = ["--policy", str(policy), "--friction-nms", "0.0005,0.001", "--mcap-envs", "0,1"]
    assert truss_eval.main([*argv, "--mcap", str(out["section eval"][1])]) == 0
    for name, n in (("ring rollout", SECTIONS), ("ring rollout N=6", 6)):
        argv = ["--structure", "ring", "--sections", str(n), "--tension-csv", str(tension), "--out", str(tmp / "r.csv")]
        assert rollout.main([*argv, "--mcap", str(out[name][1])]) == 0
    ring_policy = REPO / "assets" / "policies" / "ring-m24-damped" / "exported" / "policy.pt"  # 24 motors
    argv = ["--structure", "ring", "--policy", str(ring_policy), "--friction-nms", "0.001"]
    assert truss_eval.main([*argv, "--mcap", str(out["ring eval"][1])]) == 0
    return out


@pytest.fixture(scope="module")
def contents(logs):
    """{name: Log}: channels with their schemas, every message decoded, metadata, attachments."""
    return {name: Log.read(path) for name, (_, path) in logs.items()}


class Log:
    def __init__(self, schemas, messages, metadata, attachments):
        self.schemas = schemas  # topic -> (schema name, message Descriptor from the file's FileDescriptorSet)
        self.messages = messages  # topic -> decoded messages in log-time order
        self.metadata = metadata  # name -> {key: value}, in file order
        self.attachments = attachments  # [(name, media type, data)]

    @classmethod
    def read(cls, path):
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            schemas = {
                c.topic: (summary.schemas[c.schema_id].name, descriptor_of(summary.schemas[c.schema_id]))
                for c in summary.channels.values()
            }
            messages = {}
            for _, channel, _, decoded in reader.iter_decoded_messages(log_time_order=True):
                messages.setdefault(channel.topic, []).append(decoded)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            attachments = [(a.name, a.media_type, bytes(a.data)) for a in reader.iter_attachments()]
        return cls(schemas, messages, metadata, attachments)

    def frames(self):
        """Every frame the log's /tf names, and {child: parent}."""
        parents = {t.child_frame_id: t.parent_frame_id for m in self.messages["/tf"] for t in m.transforms}
        return set(parents) | set(parents.values()), parents


def descriptor_of(schema):
    """The message Descriptor of a protobuf schema record, built from the FileDescriptorSet it stores."""
    files = list(descriptor_pb2.FileDescriptorSet.FromString(schema.data).file)
    pool, added = descriptor_pool.DescriptorPool(), set()
    while files:  # dependencies first, whatever order the set lists them in
        ready = [fd for fd in files if set(fd.dependency) <= added]
        assert ready, f"{schema.name}: the stored FileDescriptorSet misses a dependency"
        for fd in ready:
            pool.Add(fd)
            added.add(fd.name)
            files.remove(fd)
    return pool.FindMessageTypeByName(schema.name)


def logs_of(structure):
    return [name for name in LOG_NAMES if name.split()[0] == structure]


# --- the layouts and their message paths --------------------------------------------------------
def load(structure):
    return json.loads(LAYOUTS[structure].read_text())


def leaves(tree):
    """The panel ids of a mosaic tree, left to right."""
    if isinstance(tree, str):
        return [tree]
    return leaves(tree["first"]) + leaves(tree["second"])


def panel_type(panel_id):
    return panel_id.split("!")[0]


def panels_of(layout, kind):
    return {pid: cfg for pid, cfg in layout["configById"].items() if panel_type(pid) == kind}


_TOPIC = re.compile(r"/[A-Za-z0-9_/-]*[A-Za-z0-9_]")
_STEP = re.compile(r"\.(?P<field>[A-Za-z_]\w*)|\[(?P<index>\d+)\]|\[(?P<start>\d*):(?P<stop>\d*)\]")


def parse_path(path):
    """A message path -> (topic, [("field", name) | ("index", i) | ("slice", start, stop)]).

    Fields, indices and slices are what the shipped layouts use; anything else (filters, variables,
    math modifiers) is refused here, so a path the test does not understand fails it."""
    topic = _TOPIC.match(path)
    assert topic, f"{path!r}: no topic name at the start"
    steps, pos = [], topic.end()
    while pos < len(path):
        m = _STEP.match(path, pos)
        assert m, f"{path!r}: cannot parse {path[pos:]!r}"
        if m["field"]:
            steps.append(("field", m["field"]))
        elif m["index"]:
            steps.append(("index", int(m["index"])))
        else:
            steps.append(("slice", int(m["start"] or 0), int(m["stop"]) if m["stop"] else None))
        pos = m.end()
    return topic.group(), steps


NUMERIC = {
    FieldDescriptor.TYPE_DOUBLE,
    FieldDescriptor.TYPE_FLOAT,
    FieldDescriptor.TYPE_INT32,
    FieldDescriptor.TYPE_UINT32,
    FieldDescriptor.TYPE_INT64,
    FieldDescriptor.TYPE_UINT64,
    FieldDescriptor.TYPE_BOOL,
}


def resolve(descriptor, steps, path):
    """Walk the steps through the schema: (leaf field or None for the whole message, repeated and
    not indexed, sliced). Fails naming the field that is not in the schema."""
    leaf, pending, sliced = None, False, False
    for step in steps:
        if step[0] == "field":
            assert leaf is None or (leaf.message_type is not None and not pending), (
                f"{path}: .{step[1]} after a field that is not a message"
            )
            message = descriptor if leaf is None else leaf.message_type
            names = sorted(message.fields_by_name)
            assert step[1] in message.fields_by_name, f"{path}: {message.full_name} has no field {step[1]} ({names})"
            leaf = message.fields_by_name[step[1]]
            pending = leaf.is_repeated if hasattr(leaf, "is_repeated") else leaf.label == leaf.LABEL_REPEATED
        else:
            assert pending, f"{path}: {step} indexes a field that is not repeated"
            pending, sliced = False, sliced or step[0] == "slice"
    return leaf, pending, sliced


def evaluate(message, steps):
    """The values a path selects from one decoded message (Foxglove: nothing past an array's end)."""
    values = [message]
    for step in steps:
        if step[0] == "field":
            values = [getattr(v, step[1]) for v in values]
        elif step[0] == "index":
            values = [v[step[1]] for v in values if step[1] < len(v)]
        else:
            values = [x for v in values for x in list(v)[step[1] : step[2]]]
    return values


def message_paths(layout):
    """(panel id, role, path) of every message path in a layout's panels. role: "timestamp" or "index"
    (Plot series), "state" (StateTransitions), "raw" (RawMessages / Table), "scene" (a 3D topic)."""
    out = []
    for pid, cfg in layout["configById"].items():
        kind = panel_type(pid)
        if kind == "Plot":
            out += [(pid, cfg["xAxisVal"], p["value"]) for p in cfg["paths"]]
        elif kind == "StateTransitions":
            out += [(pid, "state", p["value"]) for p in cfg["paths"]]
        elif kind in ("RawMessages", "Table"):
            out.append((pid, "raw", cfg["topicPath"]))
        elif kind == "3D":
            out += [(pid, "scene", topic) for topic, s in cfg["topics"].items() if s.get("visible")]
    return out


# --- the layout files ----------------------------------------------------------------------------
@pytest.mark.parametrize("structure", LAYOUTS)
def test_layout_is_a_foxglove_layout_file(structure):
    layout = load(structure)
    assert set(layout) == TOP_KEYS
    assert layout["globalVariables"] == {} and layout["userNodes"] == {}
    assert layout["playbackConfig"]["speed"] > 0
    ids = leaves(layout["layout"])
    assert sorted(ids) == sorted(layout["configById"]), "every panel placed once, none without settings"
    assert {panel_type(i) for i in ids} <= PANEL_TYPES and all(re.fullmatch(r"[\w.]+![\w-]+", i) for i in ids)

    def splits(tree):
        if isinstance(tree, dict):
            yield tree
            yield from splits(tree["first"])
            yield from splits(tree["second"])

    for node in splits(layout["layout"]):
        assert set(node) == {"first", "second", "direction", "splitPercentage"}
        assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
    for pid, cfg in layout["configById"].items():
        assert cfg["foxglovePanelTitle"], f"{pid} has a title"
        kind = panel_type(pid)
        if kind in ("Plot", "StateTransitions"):
            assert cfg["paths"] and cfg["isSynced"], pid  # time axes kept in step across the panels
            for p in cfg["paths"]:
                # the truss messages have no header stamp: the log time (simulation time) it is
                assert p["timestampMethod"] == "receiveTime" and p["label"], (pid, p)
        if kind == "Plot":
            assert cfg["xAxisVal"] in ("timestamp", "index") and all(p["enabled"] for p in cfg["paths"])
        if kind == "3D":
            assert cfg["followTf"] == "world" and cfg["cameraState"]["distance"] > 0
            assert set(cfg["cameraState"]) >= {"distance", "phi", "thetaOffset", "target", "targetOffset"}


def test_ring_layout_shows_the_ring_phi_k_tensions_and_latches():
    layout = load("ring")
    (three_d,) = panels_of(layout, "3D").values()
    assert {t for t, s in three_d["topics"].items() if s["visible"]} == {"/env0/scene"}
    plots = {tuple(p["value"] for p in cfg["paths"]): cfg for cfg in panels_of(layout, "Plot").values()}
    phi_k = tuple(f"{STATE}.phi_rad[{k}]" for k in range(SECTIONS))
    assert plots[phi_k]["xAxisVal"] == "timestamp", "phi_k(t): one series per section of the default ring"
    assert plots[(f"{STATE}.phi_rad[:]",)]["xAxisVal"] == "index", "phi over k at the playback time, any N"
    motors = tuple(f"{STATE}.motor_tension_n[{m}]" for m in range(SECTIONS))  # M <= N motors
    assert plots[motors]["xAxisVal"] == "timestamp"
    assert len({p["color"] for p in plots[phi_k]["paths"]}) == SECTIONS, "a colour per section"
    latch = [p for _, role, p in message_paths(layout) if p.split(".")[0] == "/latch"]
    assert "/latch" in latch and "/latch.section" in latch and "/latch.latch_velocity_rad_s" in latch
    assert ("/latch",) == tuple(cfg["topicPath"] for cfg in panels_of(layout, "RawMessages").values())


def test_section_layout_shows_the_section_phi_phidot_torque_and_the_latch():
    layout = load("section")
    (three_d,) = panels_of(layout, "3D").values()
    assert {t for t, s in three_d["topics"].items() if s["visible"]} == {"/env0/scene"}
    series = {p["value"] for cfg in panels_of(layout, "Plot").values() for p in cfg["paths"]}
    assert series == {f"{STATE}.phi_rad", f"{STATE}.phidot_rad_s", f"{STATE}.torque_nm"}
    assert [cfg["topicPath"] for cfg in panels_of(layout, "RawMessages").values()] == ["/latch"]
    assert [p["value"] for cfg in panels_of(layout, "StateTransitions").values() for p in cfg["paths"]] == [
        f"{STATE}.latched"
    ]


# --- the layouts against the logs ----------------------------------------------------------------
@pytest.mark.parametrize("name", LOG_NAMES)
def test_every_topic_a_panel_uses_is_a_channel_of_the_log(contents, logs, name):
    structure, _ = logs[name]
    log = contents[name]
    for pid, role, path in message_paths(load(structure)):
        topic, _ = parse_path(path)
        assert topic in log.schemas, f"{pid}: {topic} is not a channel of the {name} log ({sorted(log.schemas)})"
        if role == "scene":
            assert log.schemas[topic][0] == "foxglove.SceneUpdate", pid


@pytest.mark.parametrize("name", LOG_NAMES)
def test_every_message_path_names_fields_of_its_topics_schema(contents, logs, name):
    structure, _ = logs[name]
    log = contents[name]
    for pid, role, path in message_paths(load(structure)):
        topic, steps = parse_path(path)
        leaf, unindexed, sliced = resolve(log.schemas[topic][1], steps, path)
        if role in ("timestamp", "state"):  # one value per message: a number (Plot), a state
            assert leaf is not None and leaf.type in NUMERIC and not unindexed and not sliced, f"{pid}: {path}"
        elif role == "index":  # an array of numbers, plotted over its index
            assert leaf is not None and leaf.type in NUMERIC and sliced, f"{pid}: {path}"


@pytest.mark.parametrize("structure", LAYOUTS)
def test_every_series_and_state_draws_from_the_logs(contents, structure):
    """Each Plot series and StateTransitions path yields values from the logs of its structure; phi
    and the latch events from every one of them at the default size (every section of 24)."""
    for pid, role, path in message_paths(load(structure)):
        if role not in ("timestamp", "index", "state"):
            continue
        topic, steps = parse_path(path)
        drawn = {n: sum(len(evaluate(m, steps)) for m in contents[n].messages[topic]) for n in logs_of(structure)}
        assert any(drawn.values()), f"{pid}: {path} selects nothing in {list(drawn)}"
        if ".phi_rad" in path or topic == "/latch":
            empty = [n for n, c in drawn.items() if not c and "N=" not in n]
            assert not empty, f"{pid}: {path} selects nothing in {empty}"


def test_ring_layout_on_a_ring_of_another_size(contents):
    """N = 6: phi_0..phi_5 are drawn and phi_6..phi_23 stay empty (a path past an array's end
    selects nothing, no error); the index plot shows all N, whatever N."""
    states = contents["ring rollout N=6"].messages[STATE]
    assert len(states[-1].phi_rad) == 6
    for k in range(SECTIONS):
        drawn = [v for m in states for v in evaluate(m, parse_path(f"{STATE}.phi_rad[{k}]")[1])]
        assert len(drawn) == (len(states) if k < 6 else 0)
    assert evaluate(states[-1], parse_path(f"{STATE}.phi_rad[:]")[1]) == list(states[-1].phi_rad)


@pytest.mark.parametrize("name", LOG_NAMES)
def test_3d_panel_renders_the_scene_in_a_frame_the_log_defines(contents, logs, name):
    structure, _ = logs[name]
    log = contents[name]
    frames, parents = log.frames()
    for cfg in panels_of(load(structure), "3D").values():
        assert cfg["followTf"] in frames
        for layer in cfg["layers"].values():
            assert layer["frameId"] in frames
        for topic, settings in cfg["topics"].items():
            entity_frames = {e.frame_id for m in log.messages[topic] for e in m.entities}
            # every entity's frame hangs off the display frame through /tf
            assert settings["visible"] and {parents.get(f) for f in entity_frames} == {cfg["followTf"]}


# --- the log names and carries its layout ---------------------------------------------------------
@pytest.mark.parametrize("name", LOG_NAMES)
def test_log_names_its_layout_and_carries_the_shipped_file(contents, logs, name):
    structure, _ = logs[name]
    log = contents[name]
    shipped = LAYOUTS[structure].read_bytes()
    assert log.metadata[METADATA_NAME] == {
        "layout": f"assets/foxglove/{structure}.json",
        "attachment": ATTACHMENT_NAME,
        "sha256": hashlib.sha256(shipped).hexdigest(),
    }
    # the other records as before, the layout's last
    assert list(log.metadata)[-1] == METADATA_NAME and {"config", "friction", "envs", "versions"} <= set(log.metadata)
    assert log.metadata["config"]["structure"] == structure
    assert log.attachments == [(ATTACHMENT_NAME, "application/json", shipped)]
    assert json.loads(log.attachments[0][2]) == load(structure)


def test_a_log_cut_short_still_carries_its_layout(logs, tmp_path):
    """The attachment is written before the first message: a killed run's file keeps it."""
    data = logs["ring eval"][1].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    found = []
    with open(cut, "rb") as f:
        try:
            for record in NonSeekingReader(f).iter_attachments():
                found.append(record)
        except Exception:  # noqa: BLE001  (the cut)
            pass
    assert [(a.name, bytes(a.data)) for a in found] == [(ATTACHMENT_NAME, LAYOUTS["ring"].read_bytes())]


def test_truss_mcap_layout_writes_the_attached_layout(logs, tmp_path, capsys):
    ring, section = logs["ring eval"][1], logs["section rollout"][1]
    out = tmp_path / "layout.json"
    assert mcap_tool.main(["layout", str(ring), "--out", str(out)]) == 0
    assert out.read_bytes() == LAYOUTS["ring"].read_bytes()
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert mcap_tool.main(["layout", str(section)]) == 0  # to stdout
    assert capsys.readouterr().out == LAYOUTS["section"].read_text()
    assert mcap_tool.main(["summary", str(section)]) == 0
    assert "foxglove layout: assets/foxglove/section.json (attached as foxglove-layout.json" in capsys.readouterr().out


def test_truss_mcap_layout_refuses_in_one_line(logs, tmp_path, capsys):
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    log = logs["section rollout"][1]
    damaged = tmp_path / "damaged.mcap"
    data = bytearray(log.read_bytes())
    at = data.index(b'"configById"')
    data[at : at + 8] = bytes(b ^ 0x5A for b in data[at : at + 8])  # inside the attached layout
    damaged.write_bytes(bytes(data))
    cases = {
        "no layout": (["layout", str(foreign)], "no Foxglove layout attached"),
        "damaged layout": (["layout", str(damaged)], "the foxglove-layout.json attachment fails its checksum"),
        "missing": (["layout", str(tmp_path / "missing.mcap")], "file not found"),
        "--out is the log": (["layout", str(log), "--out", str(log)], "is the input FILE"),
        "--out a directory": (["layout", str(log), "--out", str(tmp_path)], "--out path is a directory"),
    }
    for case, (argv, message) in cases.items():
        assert mcap_tool.main(argv) == 2, case
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], (case, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["damaged.mcap", "foreign.mcap"], "nothing written"
