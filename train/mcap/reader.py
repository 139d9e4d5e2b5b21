"""Reading a deployment log back (truss-mcap summary, truss-mcap layout): its channels, counts,
times, metadata, attachments (the Foxglove layout) and states, and the latch of every env (and
section) recomputed from the state time series alone: the control step in which `latched` turns
true is re-run from the state logged at its start (train.mcap.replay, in the dtype the file
records). A bad or damaged file is refused in one line (UsageError) naming it.

The mcap reader and the kernels are imported where used.
"""

from __future__ import annotations

import hashlib
import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from train.cli import UsageError
from train.mcap.layout import ATTACHMENT_NAME, METADATA_NAME
from train.mcap.wire import MCAP_MAGIC


@dataclass
class LogContents:
    path: Path
    channels: list  # (topic, schema name, message count)
    start_ns: int
    end_ns: int
    chunks: int
    metadata: dict
    states: dict = field(default_factory=dict)  # env -> decoded state messages in log-time order
    attachments: list = field(default_factory=list)  # (name, media type, size [bytes])

    @property
    def message_count(self) -> int:
        return sum(c for _, _, c in self.channels)

    @property
    def config(self) -> dict:
        return self.metadata.get("config", {})


def _readable_prefix(path: Path) -> tuple[int, float | None]:
    """Messages a linear reader gets from a file cut short, and the last log time [s]."""
    from mcap.reader import NonSeekingReader

    count, last = 0, None
    with path.open("rb") as f:
        try:
            for _, _, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                count += 1
                last = message.log_time if last is None else max(last, message.log_time)
        except Exception:  # noqa: BLE001  (wherever the file was cut: a short record, a bad chunk)
            pass
    return count, None if last is None else last / 1e9


def short_error(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0][:160] if text else ""


def read_log(path: str | Path, decode_states: bool = True) -> LogContents:
    """Channels, counts, times, metadata and (decoded) state messages; UsageError on a bad file."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{'not a file' if path.exists() else 'file not found'}: {path}")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(len(MCAP_MAGIC))
        f.seek(max(size - len(MCAP_MAGIC), 0))
        tail = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        raise UsageError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    if size < 2 * len(MCAP_MAGIC) or tail != MCAP_MAGIC:
        count, last = _readable_prefix(path)
        until = f" up to t = {last:.3f} s" if last is not None else ""
        raise UsageError(
            f"{path}: truncated MCAP file (no footer: the writer never finished, e.g. it was "
            f"killed); {count} complete message(s){until} are readable"
        )
    try:
        with path.open("rb") as f:
            reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            if summary is not None and summary.statistics is not None:
                st = summary.statistics
                schemas = {i: s.name for i, s in summary.schemas.items()}
                channels = [
                    (c.topic, schemas.get(c.schema_id, ""), st.channel_message_counts.get(c.id, 0))
                    for c in sorted(summary.channels.values(), key=lambda c: c.id)
                ]
                start, end, chunks = st.message_start_time, st.message_end_time, st.chunk_count
            else:  # no summary section: count in one pass
                counts, names, start, end = {}, {}, None, None
                f.seek(0)
                for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(log_time_order=False):
                    counts[channel.topic] = counts.get(channel.topic, 0) + 1
                    names[channel.topic] = schema.name if schema else ""
                    start = message.log_time if start is None else min(start, message.log_time)
                    end = message.log_time if end is None else max(end, message.log_time)
                channels = [(t, names[t], c) for t, c in counts.items()]
                start, end, chunks = start or 0, end or 0, 0
            log = LogContents(path, channels, start, end, chunks, metadata)
            if summary is not None:
                log.attachments = [(a.name, a.media_type, a.data_size) for a in summary.attachment_indexes]
            topics = [t for t, name, _ in channels if name in ("truss.SectionState", "truss.RingState")]
            if decode_states and topics:
                f.seek(0)
                reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
                for _, _, _, msg in reader.iter_decoded_messages(topics=topics, log_time_order=True):
                    log.states.setdefault(int(msg.env), []).append(msg)
    except (McapError, ValueError, EOFError, OSError) as err:
        raise UsageError(f"{path}: unreadable MCAP file ({type(err).__name__}: {short_error(err)})") from None
    except Exception as err:  # noqa: BLE001  (a damaged chunk fails in zstd or protobuf, past mcap's checks)
        raise UsageError(
            f"{path}: damaged MCAP file, a chunk or message does not decode ({type(err).__name__}: {short_error(err)})"
        ) from None
    return log


def read_attached_layout(path: str | Path) -> bytes:
    """The Foxglove layout a log carries (the attachment foxglove-layout.json), checked against its
    record's CRC and the sha256 the "foxglove" metadata record gives; UsageError on a bad file, a
    damaged attachment or a log without one."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    log = read_log(path, decode_states=False)  # a missing, foreign, cut or damaged file: its one-line error
    path = log.path
    if not any(name == ATTACHMENT_NAME for name, _, _ in log.attachments):
        raise UsageError(f"{path}: no Foxglove layout attached (no {ATTACHMENT_NAME} attachment)")
    try:
        with path.open("rb") as f:
            (index,) = [a for a in make_reader(f).get_summary().attachment_indexes if a.name == ATTACHMENT_NAME]
            f.seek(index.offset)
            record = f.read(index.length)
    except (McapError, ValueError, EOFError, OSError) as err:
        raise UsageError(f"{path}: unreadable MCAP file ({type(err).__name__}: {short_error(err)})") from None
    # an attachment record: opcode (1 byte), length (8), then its fields, the data, and the CRC-32
    # of all of them (mcap's Python reader skips it)
    content = record[9:]
    crc = int.from_bytes(content[-4:], "little")
    data = content[-4 - index.data_size : -4]
    expected = log.metadata.get(METADATA_NAME, {}).get("sha256")
    if (crc and zlib.crc32(content[:-4]) != crc) or (expected and hashlib.sha256(data).hexdigest() != expected):
        raise UsageError(f"{path}: damaged MCAP file, the {ATTACHMENT_NAME} attachment fails its checksum")
    return bytes(data)


def _geometry(config: dict, path: Path):
    from kernels.geometry import SectionGeometry

    try:
        return SectionGeometry(**json.loads(config["geometry"]))
    except (KeyError, TypeError, ValueError, RecursionError) as err:
        raise UsageError(f"{path}: the log's config metadata has no usable geometry ({short_error(err)})") from None


def recompute_latches(log: LogContents) -> list[dict]:
    """Per env (ring: per env and section) the latch from the state time series: dicts with env,
    section, latched, t_latch_s, latch_velocity_rad_s, group, step, last_t_s, last_phi_rad."""
    config = log.config
    structure = config.get("structure")
    if structure not in ("section", "ring"):
        raise UsageError(f"{log.path}: no truss config metadata (structure {structure!r}): not a truss-deploy log")
    geometry = _geometry(config, log.path)
    dtype = config.get("sim_dtype", "float64")
    out = []
    if structure == "section":
        from train.mcap.replay import section_latch_in_step

        for env, states in sorted(log.states.items()):
            row = {
                "env": env,
                "section": 0,
                "latched": False,
                "t_latch_s": math.nan,
                "latch_velocity_rad_s": math.nan,
                "group": 0,
                "step": -1,
                "last_t_s": states[-1].t_s,
                "last_phi_rad": states[-1].phi_rad,
            }
            first = next((j for j, s in enumerate(states) if s.latched), None)
            if first is not None:
                row["latched"], row["step"] = True, states[first].step
                if first > 0 and states[first - 1].step == states[first].step - 1:
                    prev, cur = states[first - 1], states[first]
                    t, v = section_latch_in_step(
                        geometry, cur.friction_nms, cur.step, prev.phi_rad, prev.phidot_rad_s, cur.torque_nm, dtype
                    )
                    row["t_latch_s"], row["latch_velocity_rad_s"] = float(t[0]), float(v[0])
            out.append(row)
        return out
    from kernels.ring import MODE_LATCHED, RingParams
    from train.mcap.replay import ring_latch_in_step

    try:
        params = RingParams(**json.loads(config["ring"]))
    except (KeyError, TypeError, ValueError) as err:
        raise UsageError(f"{log.path}: the config metadata has no usable ring parameters ({err})") from None
    frictions = log.metadata.get("friction", {})
    for env, states in sorted(log.states.items()):
        n = params.sections
        rows = [
            {
                "env": env,
                "section": s,
                "latched": False,
                "t_latch_s": math.nan,
                "latch_velocity_rad_s": math.nan,
                "group": -1,
                "step": -1,
                "last_t_s": states[-1].t_s,
                "last_phi_rad": states[-1].phi_rad[s],
            }
            for s in range(n)
        ]
        friction = json.loads(frictions.get(f"env{env}", "null"))
        for prev, cur in zip(states[:-1], states[1:]):
            new = [s for s in range(n) if cur.hinge_mode[s] == MODE_LATCHED and prev.hinge_mode[s] != MODE_LATCHED]
            if not new:
                continue
            if cur.step == prev.step + 1 and friction is not None:
                t, v, g = ring_latch_in_step(
                    geometry,
                    params,
                    friction,
                    cur.step,
                    prev.phi_rad,
                    prev.phidot_rad_s,
                    prev.hinge_mode,
                    prev.base_pos_m,
                    prev.base_vel_m_s,
                    cur.motor_tension_n,
                    dtype,
                )
            else:
                t = v = [math.nan] * n
                g = [-1] * n
            for s in new:
                rows[s].update(
                    latched=True,
                    t_latch_s=float(t[s]),
                    latch_velocity_rad_s=float(v[s]),
                    group=int(g[s]),
                    step=int(cur.step),
                )
        out.extend(rows)
    return out


def format_summary(log: LogContents, latches: list[dict]) -> str:
    lines = [
        f"{log.path}: {log.message_count} messages on {len(log.channels)} channels, {log.chunks} chunks, "
        f"duration {(log.end_ns - log.start_ns) / 1e9:.3f} s (t = {log.start_ns / 1e9:.3f} to "
        f"{log.end_ns / 1e9:.3f} s)"
    ]
    c = log.config
    lines.append(
        f"structure {c.get('structure', '?')}, sim {c.get('sim_dtype', '?')} on {c.get('sim_device', '?')}"
        + (f", command {c['command']}" if "command" in c else "")
        + f"; metadata: {', '.join(log.metadata)}"
    )
    layout = log.metadata.get(METADATA_NAME, {})
    if "layout" in layout:
        attached = [a for a in log.attachments if a[0] == layout.get("attachment")]
        lines.append(
            f"foxglove layout: {layout['layout']}"
            + (f" (attached as {attached[0][0]}, {attached[0][2]} bytes)" if attached else " (not attached)")
        )
    width = max([len(t) for t, _, _ in log.channels] + [7])
    swidth = max([len(s) for _, s, _ in log.channels] + [6])
    lines.append(f"  {'channel':<{width}}  {'schema':<{swidth}}  {'messages':>8}")
    lines += [f"  {t:<{width}}  {s:<{swidth}}  {n:>8}" for t, s, n in log.channels]
    lines.append("latch, recomputed from the state time series (not from /latch):")
    ring = c.get("structure") == "ring"
    for r in latches:
        who = f"env {r['env']} section {r['section']}" if ring else f"env {r['env']}"
        if not r["latched"]:
            lines.append(f"  {who}: not latched by t = {r['last_t_s']:.3f} s (phi = {r['last_phi_rad']:.6f} rad)")
        elif math.isnan(r["t_latch_s"]):
            lines.append(f"  {who}: latched in step {r['step']} (the step's start state is not in the log)")
        else:
            group = f", group {r['group']}" if ring else ""
            lines.append(
                f"  {who}: latch time {r['t_latch_s']:.6f} s, latch velocity "
                f"{r['latch_velocity_rad_s']:.6f} rad/s (step {r['step']}{group})"
            )
    return "\n".join(lines)
