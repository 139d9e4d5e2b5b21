"""Deployments to MCAP, viewable in Foxglove, written as the run goes (one write per control step).

Channels, for every logged env i (log times: simulation time in ns from t = 0):

    /env{i}/scene  foxglove.SceneUpdate      every rod as a CylinderPrimitive coloured by the state
                                             of its section's hinges (free, latched, at the fold
                                             stop), and all rods as one LINE_LIST LinePrimitive
                                             (point 2j to 2j+1 = rod j), in frame env{i}
    /tf            foxglove.FrameTransforms  world -> env{i}: the envs side by side along x
    /env{i}/state  truss.SectionState        phi_rad, phidot_rad_s, torque_nm, reward, latched, ..
                   truss.RingState           the same per section (arrays), tension_n, hinge_mode,
                                             the motor command and vertical 0's position/velocity
    /latch         truss.LatchEvent          one per env (section) that latches, at the latch time

torque_nm, tension_n and the motor command are those applied over the control step that ends at
the message's time (zero at t = 0). A state message carries the whole state the simulator steps
from, so the latch inside a step (time and velocity) can be recomputed from two consecutive
state messages by re-running that one step with the project's kernel: `section_latch_in_step`,
`ring_latch_in_step`. `truss-mcap summary` does so; so do SectionLogger's latch events (the
section callbacks pass no latch record), while RingLogger's take the RingState's own record.

In Foxglove: a 3D panel shows the scene (display frame "world"); a Plot panel takes paths such
as `/env0/state.phi_rad` or, for the ring, `/env0/state.phi_rad[3]`.

Metadata records: "config" (structure, geometry, ring parameters, sim dtype and device, the
command's own items, seed), "friction" (per logged env [N m s]), "envs" (ids, frames, offsets),
"versions" (packages), and any mapping the caller passes (e.g. "policy": path, sha256).

The file is chunked (zstd) and the chunk in progress is finished and flushed to disk at least
every `flush_interval_s` of wall time: a run killed outright leaves a file whose complete chunks a
linear reader (mcap's NonSeekingReader) still reads, only the summary section is missing. SIGINT
during a write is held until the write is done, so an interrupted run closes (`close()` in a
finally) a complete file with everything logged up to the interruption.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np

from train.cli import UsageError

MCAP_MAGIC = b"\x89MCAP0\r\n"
FLUSH_INTERVAL_S = 1.0
CHUNK_SIZE_BYTES = 1 << 20
SECTION_SPACING_M = 1.0  # the bay is at most 2a = 0.58 m wide
PRIMITIVES = ("cylinders", "lines")

# Display only: the outer diameters of Table 1 (verticals use the horizontal tube).
TUBE_M = 0.012
DIAGONAL_TUBE_M = 0.010
SECTION_ROD_DIAMETERS_M = (TUBE_M,) * 6 + (DIAGONAL_TUBE_M,) * 2  # kernels.section.ROD_NAMES
RING_ROD_DIAMETERS_M = (TUBE_M,) * 5 + (DIAGONAL_TUBE_M,) * 2  # kernels.ring.RING_ROD_NAMES

# RGBA by hinge mode (kernels.ring: 0 free, 1 latched, 2 at the fold stop); verticals in grey.
MODE_COLORS = np.array([[0.95, 0.55, 0.10, 1.0], [0.20, 0.75, 0.30, 1.0], [0.85, 0.20, 0.20, 1.0]])
VERTICAL_COLOR = np.array([0.60, 0.60, 0.65, 1.0])
LINE_COLOR = (0.15, 0.15, 0.15, 1.0)
LINE_THICKNESS_PX = 1.5

_VERSIONED = (
    "truss-deploy",
    "mcap",
    "mcap-protobuf-support",
    "foxglove-schemas-protobuf",
    "protobuf",
    "zstandard",
    "numpy",
    "warp-lang",
    "torch",
    "rsl-rl-lib",
)


# --- the project's own messages, built at run time (no protoc step) -----------------------
def _build_messages():
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    types = {"double": F.TYPE_DOUBLE, "uint32": F.TYPE_UINT32, "int32": F.TYPE_INT32, "bool": F.TYPE_BOOL}
    fdp = descriptor_pb2.FileDescriptorProto(name="truss/deploy.proto", package="truss", syntax="proto3")

    def message(name, fields):
        m = fdp.message_type.add(name=name)
        for number, spec in enumerate(fields, start=1):
            kind, fname = spec.split()
            optional, repeated = kind.startswith("?"), kind.startswith("*")
            f = m.field.add(
                name=fname,
                number=number,
                type=types[kind.lstrip("?*")],
                label=F.LABEL_REPEATED if repeated else F.LABEL_OPTIONAL,
            )
            if optional:  # proto3 presence: a synthetic oneof
                f.proto3_optional = True
                f.oneof_index = len(m.oneof_decl)
                m.oneof_decl.add(name="_" + fname)

    message(
        "SectionState",
        [
            "double t_s",
            "uint32 step",
            "uint32 env",
            "double phi_rad",
            "double phidot_rad_s",
            "double phi_deg",
            "double torque_nm",
            "?double reward",
            "bool latched",
            "double friction_nms",
        ],
    )
    message(
        "RingState",
        [
            "double t_s",
            "uint32 step",
            "uint32 env",
            "*double phi_rad",
            "*double phidot_rad_s",
            "*double phi_deg",
            "*double tension_n",
            "*int32 hinge_mode",
            "*bool latched",
            "uint32 sections_latched",
            "*double motor_command",
            "*double motor_tension_n",
            "*double base_pos_m",
            "*double base_vel_m_s",
            "?double reward",
        ],
    )
    message(
        "LatchEvent",
        [
            "double t_latch_s",
            "uint32 env",
            "uint32 section",
            "double latch_velocity_rad_s",
            "int32 group",
            "uint32 step",
        ],
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {
        m.name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"truss.{m.name}")) for m in fdp.message_type
    }


MESSAGES = _build_messages()
SectionState, RingState, LatchEvent = (MESSAGES[n] for n in ("SectionState", "RingState", "LatchEvent"))


# --- protobuf wire format for the bulk of the scene (numpy, no per-field Python) ----------
def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        out.append(low | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _fixed(fields) -> tuple[bytes, dict]:
    """[(field number, slot name | sub-fields)] -> (template, {slot: byte offset}) of a message
    whose fields are all present: doubles (wire type 1) and nested messages of such."""
    buf, slots = bytearray(), {}
    for number, spec in fields:
        if isinstance(spec, str):
            buf += _key(number, 1)
            slots[spec] = len(buf)
            buf += bytes(8)
        else:
            sub, sub_slots = _fixed(spec)
            buf += _key(number, 2) + _varint(len(sub))
            slots.update({k: len(buf) + v for k, v in sub_slots.items()})
            buf += sub
    return bytes(buf), slots


_XYZ = [(1, "x"), (2, "y"), (3, "z")]
# SceneEntity.cylinders (10): CylinderPrimitive {pose {position, orientation}, size, bottom_scale,
# top_scale, color}; SceneEntity.lines (11) LinePrimitive.points (5): Point3.
_CYLINDER = _fixed(
    [
        (
            10,
            [
                (1, [(1, [(1, "px"), (2, "py"), (3, "pz")]), (2, [(1, "qx"), (2, "qy"), (3, "qz"), (4, "qw")])]),
                (2, [(1, "sx"), (2, "sy"), (3, "sz")]),
                (3, "bottom"),
                (4, "top"),
                (5, [(1, "r"), (2, "g"), (3, "b"), (4, "a")]),
            ],
        )
    ]
)
_POINT = _fixed([(5, _XYZ)])


def _records(template: tuple[bytes, dict], count: int, values: dict) -> np.ndarray:
    """`count` copies of a fixed-layout record with its double slots filled: (count, size) uint8.

    A scalar value goes into the template once; arrays (count,) are written in one scatter."""
    raw, slots = template
    base = bytearray(raw)
    columns, offsets = [], []
    for name, offset in slots.items():
        v = values[name]
        if np.ndim(v) == 0:
            base[offset : offset + 8] = struct.pack("<d", float(v))
        else:
            columns.append(v)
            offsets.append(offset)
    out = np.empty((count, len(raw)), dtype=np.uint8)
    out[:] = np.frombuffer(bytes(base), dtype=np.uint8)
    if columns:  # a structured view: one strided copy per slot
        names = [f"f{j}" for j in range(len(columns))]
        view = out.view(
            np.dtype({"names": names, "formats": ["<f8"] * len(names), "offsets": offsets, "itemsize": len(raw)})
        ).reshape(count)
        for name, v in zip(names, columns):
            view[name] = v
    return out


def _ns(t_s: float) -> int:
    return int(round(float(t_s) * 1e9))


class SceneEncoder:
    """foxglove.SceneUpdate bytes of rods given by their endpoints, for many envs at once."""

    def __init__(self, diameters_m, primitives=PRIMITIVES, entity_id: str = "truss"):
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion

        bad = [p for p in primitives if p not in PRIMITIVES]
        if bad or not primitives:
            raise ValueError(f"primitives must be some of {', '.join(PRIMITIVES)}, got {bad or primitives!r}")
        self.primitives = tuple(primitives)
        self.diameters_m = np.asarray(diameters_m, dtype=np.float64)
        self.entity_id = entity_id
        line = LinePrimitive(
            type=LinePrimitive.LINE_LIST,
            pose=Pose(orientation=Quaternion(w=1.0)),
            thickness=LINE_THICKNESS_PX,
            scale_invariant=True,
            color=Color(r=LINE_COLOR[0], g=LINE_COLOR[1], b=LINE_COLOR[2], a=LINE_COLOR[3]),
        )
        self._line_head = line.SerializeToString()

    def encode(self, endpoints_m: np.ndarray, colors: np.ndarray, t_s: float, frame_ids) -> list[bytes]:
        """endpoints (envs, rods, 2, 3) [m], colors (envs, rods, 4) -> one SceneUpdate per env."""
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        from google.protobuf.timestamp_pb2 import Timestamp

        e = np.asarray(endpoints_m, dtype=np.float64)
        n_env, n_rod = e.shape[:2]
        parts = []
        if "cylinders" in self.primitives:
            p, q = e[:, :, 0].reshape(-1, 3), e[:, :, 1].reshape(-1, 3)
            d = q - p
            length = np.linalg.norm(d, axis=-1)
            u = d / np.where(length > 0, length, 1.0)[:, None]
            u = np.where(u[:, 2:3] < 0, -u, u)  # a cylinder has no direction: keep its axis up
            # the rotation taking z to u: (z x u, 1 + z.u), normalized (1 + u_z >= 1)
            quat = np.stack([-u[:, 1], u[:, 0], np.zeros_like(length), 1.0 + u[:, 2]], axis=-1)
            quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
            centre = 0.5 * (p + q)
            dia = np.broadcast_to(self.diameters_m, (n_env, n_rod)).reshape(-1)
            c = np.asarray(colors, dtype=np.float64).reshape(-1, 4)
            cyl = _records(
                _CYLINDER,
                n_env * n_rod,
                {
                    "px": centre[:, 0],
                    "py": centre[:, 1],
                    "pz": centre[:, 2],
                    "qx": quat[:, 0],
                    "qy": quat[:, 1],
                    "qz": quat[:, 2],
                    "qw": quat[:, 3],
                    "sx": dia,
                    "sy": dia,
                    "sz": length,
                    "bottom": 1.0,
                    "top": 1.0,
                    "r": c[:, 0],
                    "g": c[:, 1],
                    "b": c[:, 2],
                    "a": c[:, 3],
                },
            )
            parts.append(cyl.reshape(n_env, -1))
        if "lines" in self.primitives:
            flat = e.reshape(-1, 3)
            pts = _records(_POINT, flat.shape[0], {"x": flat[:, 0], "y": flat[:, 1], "z": flat[:, 2]})
            parts.append(pts.reshape(n_env, -1))
        secs, nanos = divmod(_ns(t_s), 1_000_000_000)
        out = []
        for i in range(n_env):
            head = SceneEntity(
                timestamp=Timestamp(seconds=secs, nanos=nanos),
                frame_id=frame_ids[i],
                id=self.entity_id,
                frame_locked=True,
            ).SerializeToString()
            body = [head]
            for kind, part in zip([k for k in PRIMITIVES if k in self.primitives], parts):
                if kind == "cylinders":
                    body.append(part[i].tobytes())
                else:
                    line = self._line_head + part[i].tobytes()
                    body.append(_key(11, 2) + _varint(len(line)) + line)
            entity = b"".join(body)
            out.append(_key(2, 2) + _varint(len(entity)) + entity)  # SceneUpdate.entities
        return out


# --- latch recomputation: the simulator's own sub-step latch, from the state at a step's start
_NP_DTYPES = {"float32": np.float32, "float64": np.float64}


def _check_dtype(name: str) -> None:
    if name not in _NP_DTYPES:
        raise ValueError(f"sim dtype must be float32 or float64, got {name!r}")


def _warp_dtype(name: str):
    import warp as wp

    _check_dtype(name)
    return {"float32": wp.float32, "float64": wp.float64}[name]


def section_latch_in_step(
    geometry, friction_nms, k_end, phi_rad, phidot_rad_s, torque_nm, dtype: str = "float64", device: str = "cpu"
) -> tuple[np.ndarray, np.ndarray]:
    """(latch time [s], latch velocity [rad/s]) of sections that latch in control step k_end (from
    t = (k_end - 1) dt to k_end dt), re-run from the state at its start under the step's torque
    with kernels.section; NaN where it does not latch. Arguments are arrays over the envs."""
    import kernels  # noqa: F401  (quiet Warp)
    from kernels import section

    phi = np.atleast_1d(np.asarray(phi_rad, dtype=np.float64))
    n = phi.shape[0]
    np_dtype = _NP_DTYPES[dtype]
    model = section.make_model(
        geometry, n, np.broadcast_to(friction_nms, (n,)), dtype=_warp_dtype(dtype), device=device
    )
    state = section.make_state(model, np.clip(phi, 1e-9, math.pi - 1e-12))
    state.phi_rad.assign(phi.astype(np_dtype))
    state.phidot_rad_s.assign(np.broadcast_to(phidot_rad_s, (n,)).astype(np_dtype))
    state.step_count.assign(np.broadcast_to(np.asarray(k_end) - 1, (n,)).astype(np.int32))
    control = section.make_control(model)
    control.torque_nm.assign(np.broadcast_to(torque_nm, (n,)).astype(np_dtype))
    section.step(model, state, control)
    latched = state.latched.numpy() != 0
    return (
        np.where(latched, state.t_latch_s.numpy(), np.nan),
        np.where(latched, state.phidot_latch_rad_s.numpy(), np.nan),
    )


def ring_latch_in_step(
    geometry,
    params,
    friction_nms,
    k_end,
    phi_rad,
    phidot_rad_s,
    hinge_mode,
    base_pos_m,
    base_vel_m_s,
    motor_tension_n,
    dtype: str = "float64",
    device: str = "cpu",
):
    """Latch times [s], velocities [rad/s] and groups (N,) of the sections of one ring that latch in
    control step k_end, re-run from the ring state at its start (phi, phidot, hinge_mode, vertical
    0's position and velocity) under the step's motor tensions [N] with kernels.ring; NaN / -1 where
    a section does not latch in that step. friction_nms: (N, 3) per hinge."""
    import kernels  # noqa: F401  (quiet Warp)
    from kernels import ring

    n = params.sections
    np_dtype = _NP_DTYPES[dtype]
    model = ring.make_ring_model(
        geometry, params, 1, np.asarray(friction_nms, dtype=np.float64)[None], dtype=_warp_dtype(dtype), device=device
    )
    state = ring.make_ring_state(model)
    row = lambda v, dt=np_dtype: np.asarray(v, dtype=np.float64).reshape(1, -1).astype(dt)  # noqa: E731
    state.phi_rad.assign(row(phi_rad))
    state.phidot_rad_s.assign(row(phidot_rad_s))
    mode = np.asarray(hinge_mode).reshape(1, n).astype(np.int32)
    state.hinge_mode.assign(mode)
    state.base_pos_m.assign(row(base_pos_m))
    state.base_vel_m_s.assign(row(base_vel_m_s))
    state.step_count.assign(np.array([int(k_end) - 1], dtype=np.int32))
    control = ring.make_ring_control(model)
    control.tension_n.assign(row(motor_tension_n))
    ring.ring_step(model, state, control)
    new = (state.hinge_mode.numpy()[0] == ring.MODE_LATCHED) & (mode[0] != ring.MODE_LATCHED)
    return (
        np.where(new, state.t_latch_s.numpy()[0], np.nan),
        np.where(new, state.phidot_latch_rad_s.numpy()[0], np.nan),
        np.where(new, state.latch_group.numpy()[0], -1),
    )


# --- command-line helpers -----------------------------------------------------------------
def parse_env_ids(text: str, num_envs: int, name: str = "--mcap-envs", what: str | None = None) -> list[int]:
    """Comma-separated env indices, each in [0, num_envs), no repeats; UsageError naming the bad one.

    what: how the error describes the envs there are (default: "N env(s), indices 0..N-1")."""
    what = what or f"{num_envs} env(s), indices 0..{num_envs - 1}"
    ids = []
    for item in (v.strip() for v in str(text).split(",")):
        if not item:
            continue
        try:
            i = int(item)
        except ValueError:
            raise UsageError(f"{name} must be comma-separated integers, got {item!r}") from None
        if not 0 <= i < num_envs:
            raise UsageError(f"{name} index {i} out of range: {what}")
        if i in ids:
            raise UsageError(f"{name} lists env {i} twice")
        ids.append(i)
    if not ids:
        raise UsageError(f"{name} is empty")
    return ids


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for name in _VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def _text(value) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=float)


@contextlib.contextmanager
def _sigint_held():
    """Hold SIGINT until the block is done (main thread only): a write is never cut in half."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    try:
        previous = signal.signal(signal.SIGINT, lambda sig, frame: pending.append(frame))
    except ValueError:  # not the main interpreter
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if pending:
            if callable(previous):
                previous(signal.SIGINT, pending[0])
            elif previous != signal.SIG_IGN:
                signal.raise_signal(signal.SIGINT)


# --- the loggers --------------------------------------------------------------------------
class _Logger:
    """The MCAP file, its schemas and channels, metadata, flushing and closing."""

    def __init__(
        self,
        path,
        env_ids,
        num_envs: int,
        spacing_m: float,
        state_type,
        config: dict,
        frictions: dict,
        metadata: dict | None,
        flush_interval_s: float,
        chunk_size: int,
    ):
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
        from mcap_protobuf import __version__ as mcap_protobuf_version

        self.env_ids = [int(i) for i in env_ids]
        if not self.env_ids:
            raise ValueError("env_ids is empty: log at least one env")
        bad = [i for i in self.env_ids if not 0 <= i < num_envs]
        if bad:
            raise ValueError(f"env index {bad[0]} out of range: {num_envs} env(s)")
        if len(set(self.env_ids)) != len(self.env_ids):
            raise ValueError(f"env_ids has repeats: {self.env_ids}")
        self.path = Path(path)
        self.frame_ids = [f"env{i}" for i in self.env_ids]
        self.offsets_m = [j * spacing_m for j in range(len(self.env_ids))]
        self.flush_interval_s = float(flush_interval_s)
        self.closed = False
        self._file = open(self.path, "wb")
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(
                profile="",
                library=f"truss-deploy train.mcap_log; {LIBRARY_IDENTIFIER} "
                f"mcap-protobuf-support/{mcap_protobuf_version}",
            )
            meta = {"config": {k: _text(v) for k, v in config.items()}}
            for key, value in (metadata or {}).items():
                if isinstance(value, dict):
                    meta[key] = {k: _text(v) for k, v in value.items()}
                else:
                    meta["config"][key] = _text(value)
            meta["friction"] = {"units": "N m s", **{f"env{i}": _text(f) for i, f in frictions.items()}}
            meta["envs"] = {
                "env_ids": _text(self.env_ids),
                "frame_ids": _text(self.frame_ids),
                "offsets_x_m": _text(self.offsets_m),
            }
            meta["versions"] = package_versions()
            for name, data in meta.items():
                self._writer.add_metadata(name, data)
            self._schemas, self._channels = {}, {}
            self._register("/tf", _foxglove("FrameTransforms"))
            self._register("/latch", LatchEvent)
            for i in self.env_ids:
                self._register(f"/env{i}/scene", _foxglove("SceneUpdate"))
                self._register(f"/env{i}/state", state_type)
        except BaseException:
            self._file.close()
            raise
        self._last_flush = time.monotonic()
        self._steps = 0

    def _register(self, topic: str, message_class) -> None:
        from mcap_protobuf.schema import register_schema

        name = message_class.DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = register_schema(self._writer, message_class)
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding="protobuf", schema_id=self._schemas[name]
        )

    def _write(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.add_message(channel_id=self._channels[topic], log_time=t_ns, data=data, publish_time=t_ns)

    def _write_transforms(self, t_s: float) -> None:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
        from google.protobuf.timestamp_pb2 import Timestamp

        secs, nanos = divmod(_ns(t_s), 1_000_000_000)
        stamp = Timestamp(seconds=secs, nanos=nanos)
        msg = FrameTransforms(
            transforms=[
                FrameTransform(
                    timestamp=stamp,
                    parent_frame_id="world",
                    child_frame_id=frame,
                    translation=Vector3(x=x, y=0.0, z=0.0),
                    rotation=Quaternion(w=1.0),
                )
                for frame, x in zip(self.frame_ids, self.offsets_m)
            ]
        )
        self._write("/tf", _ns(t_s), msg.SerializeToString())

    def _latch_event(self, t_latch_s, env, section, velocity, group, step) -> None:
        msg = LatchEvent(
            t_latch_s=float(t_latch_s),
            env=env,
            section=section,
            latch_velocity_rad_s=float(velocity),
            group=int(group),
            step=int(step),
        )
        # an event without a time (the step could not be re-run) goes at the step's end
        t = t_latch_s if math.isfinite(t_latch_s) else step * self._dt
        self._write("/latch", _ns(t), msg.SerializeToString())

    def _after_step(self) -> None:
        self._steps += 1
        now = time.monotonic()
        if self._steps == 1 or now - self._last_flush >= self.flush_interval_s:
            # finish the chunk and hand it to the OS: a killed run loses at most this interval
            # (mcap < 1.6 has no Writer.flush: only the chunks that filled up reach the file)
            flush = getattr(self._writer, "flush", None) or self._file.flush
            flush()
            self._last_flush = now

    def close(self) -> None:
        """Write the last chunk, the summary section and the footer; safe to call twice."""
        if self.closed:
            return
        with _sigint_held():
            self.closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _foxglove(name: str):
    import importlib

    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


def _geometry_json(geometry) -> str:
    return json.dumps(dataclasses.asdict(geometry))


class SectionLogger(_Logger):
    """Streams section deployments (kernels.section) of the envs `env_ids` to an MCAP file.

    frictions: the friction of every env [N m s] (indexed by env). `on_step` fits
    train.rollout.rollout_section's callback, `on_eval_step` envs.evaluate.evaluate's; either
    must be called at t = 0 and after every control step. sim_dtype / sim_device: those of the
    simulation, for re-running the latch step (exact on the same device and dtype).
    """

    def __init__(
        self,
        path,
        geometry,
        env_ids=(0,),
        frictions=(0.001,),
        metadata: dict | None = None,
        *,
        sim_dtype: str = "float64",
        sim_device: str = "cpu",
        primitives=PRIMITIVES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        chunk_size: int = CHUNK_SIZE_BYTES,
    ):
        self.geometry = geometry
        self.frictions = np.atleast_1d(np.asarray(frictions, dtype=np.float64))
        _check_dtype(sim_dtype)
        self.sim_dtype, self.sim_device = sim_dtype, sim_device
        self._dt = geometry.control_dt_s
        self._scene = SceneEncoder(SECTION_ROD_DIAMETERS_M, primitives, entity_id="section")
        ids = [int(i) for i in env_ids]
        config = {
            "structure": "section",
            "geometry": _geometry_json(geometry),
            "sim_dtype": sim_dtype,
            "sim_device": sim_device,
            "control_dt_s": geometry.control_dt_s,
        }
        super().__init__(
            path,
            ids,
            self.frictions.shape[0],
            SECTION_SPACING_M,
            SectionState,
            config,
            {i: float(self.frictions[i]) for i in ids if 0 <= i < self.frictions.shape[0]},
            metadata,
            flush_interval_s,
            chunk_size,
        )
        self._sel = np.asarray(self.env_ids)
        self._prev = None  # (k, phi, phidot, latched) of the logged envs at the previous call

    def on_eval_step(self, k, t_s, phi_rad, phidot_rad_s, torque_nm, reward, latched) -> None:
        """envs.evaluate.evaluate's on_step."""
        self.on_step(k, t_s, phi_rad, phidot_rad_s, torque_nm, latched, reward=reward)

    def on_step(self, k, t_s, phi_rad, phidot_rad_s, torque_nm, latched, reward=None) -> None:
        """Log control step k ending at t_s; arrays over all envs (torque: of the step just done)."""
        from kernels.section import rod_endpoints

        sel = self._sel
        phi = np.asarray(phi_rad, dtype=np.float64).reshape(-1)[sel]
        phidot = np.asarray(phidot_rad_s, dtype=np.float64).reshape(-1)[sel]
        torque = np.asarray(torque_nm, dtype=np.float64).reshape(-1)[sel]
        done = np.asarray(latched, dtype=bool).reshape(-1)[sel]
        rew = None if reward is None else np.asarray(reward, dtype=np.float64).reshape(-1)[sel]
        k = int(k)
        events = []
        if self._prev is not None:
            newly = done & ~self._prev[3]
            if newly.any():
                if self._prev[0] == k - 1:
                    t_l, v_l = section_latch_in_step(
                        self.geometry,
                        self.frictions[sel][newly],
                        k,
                        self._prev[1][newly],
                        self._prev[2][newly],
                        torque[newly],
                        self.sim_dtype,
                        self.sim_device,
                    )
                else:  # a skipped step: no state to re-run from
                    t_l = v_l = np.full(int(newly.sum()), np.nan)
                events = list(zip(np.flatnonzero(newly), t_l, v_l))
        self._prev = (k, phi, phidot, done)
        # rods coloured by the V hinges' state; the verticals stay grey
        colors = np.repeat(MODE_COLORS[done.astype(int)][:, None, :], 8, axis=1)
        colors[:, :2] = VERTICAL_COLOR
        scenes = self._scene.encode(rod_endpoints(self.geometry, phi), colors, t_s, self.frame_ids)
        t_ns = _ns(t_s)
        with _sigint_held():
            self._write_transforms(t_s)
            for j, env in enumerate(self.env_ids):
                self._write(f"/env{env}/scene", t_ns, scenes[j])
                msg = SectionState(
                    t_s=float(t_s),
                    step=k,
                    env=env,
                    phi_rad=phi[j],
                    phidot_rad_s=phidot[j],
                    phi_deg=math.degrees(phi[j]),
                    torque_nm=torque[j],
                    latched=bool(done[j]),
                    friction_nms=float(self.frictions[env]),
                )
                if rew is not None:
                    msg.reward = float(rew[j])
                self._write(f"/env{env}/state", t_ns, msg.SerializeToString())
            for j, t_l, v_l in events:
                self._latch_event(t_l, self.env_ids[j], 0, v_l, 0, k)
            self._after_step()


class RingLogger(_Logger):
    """Streams ring deployments (kernels.ring) of the rings `env_ids` to an MCAP file.

    Rod endpoints come from kernels.ring.ring_rod_endpoints (the closure is what the simulator
    keeps: vertical N is vertical 0). frictions: per ring, (R,), (R, N) or (R, N, 3) [N m s] as
    make_ring_model takes them. Call `on_state(k, state, control)` at t = 0 and after every
    control step, or `on_step` with the same arrays as numpy.
    """

    def __init__(
        self,
        path,
        geometry,
        params,
        env_ids=(0,),
        frictions=None,
        metadata: dict | None = None,
        *,
        num_envs: int | None = None,
        sim_dtype: str = "float64",
        sim_device: str = "cpu",
        primitives=PRIMITIVES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        chunk_size: int = CHUNK_SIZE_BYTES,
    ):
        from kernels import ring

        self.geometry, self.params = geometry, params
        n = params.sections
        f = np.asarray(params.friction_nms if frictions is None else frictions, dtype=np.float64)
        rings = num_envs if num_envs is not None else (f.shape[0] if f.ndim >= 1 else 1)
        self.frictions = ring.friction_array(f, rings, n)  # (R, N, 3)
        _check_dtype(sim_dtype)
        self.sim_dtype, self.sim_device = sim_dtype, sim_device
        self._dt = geometry.control_dt_s
        rods = ring.RING_ROD_NAMES
        self._vertical = np.array([name == "vertical" for name in rods] * n)
        self._section_of_rod = np.repeat(np.arange(n), len(rods))
        self._scene = SceneEncoder(np.tile(RING_ROD_DIAMETERS_M, n), primitives, entity_id="ring")
        radius = geometry.horizontal_half_m / math.sin(math.pi / n)
        ids = [int(i) for i in env_ids]
        config = {
            "structure": "ring",
            "geometry": _geometry_json(geometry),
            "ring": json.dumps(dataclasses.asdict(params)),
            "sim_dtype": sim_dtype,
            "sim_device": sim_device,
            "control_dt_s": geometry.control_dt_s,
            "sections": n,
        }
        super().__init__(
            path,
            ids,
            rings,
            2.0 * radius + 1.0,
            RingState,
            config,
            {i: self.frictions[i].tolist() for i in ids if 0 <= i < rings},
            metadata,
            flush_interval_s,
            chunk_size,
        )
        self._sel = np.asarray(self.env_ids)
        self._prev_mode = None

    def on_state(self, k, state, control, reward=None) -> None:
        """Log a kernels.ring RingState after control step k (its RingControl: the step's motor tensions)."""
        self.on_step(
            k,
            k * self._dt,
            state.phi_rad.numpy(),
            state.phidot_rad_s.numpy(),
            state.hinge_mode.numpy(),
            state.tension_n.numpy(),
            control.tension_n.numpy() if k > 0 else np.zeros(control.tension_n.shape),
            state.base_pos_m.numpy(),
            state.base_vel_m_s.numpy(),
            state.t_latch_s.numpy(),
            state.phidot_latch_rad_s.numpy(),
            state.latch_group.numpy(),
            reward=reward,
        )

    def on_step(
        self,
        k,
        t_s,
        phi_rad,
        phidot_rad_s,
        hinge_mode,
        tension_n,
        motor_tension_n,
        base_pos_m,
        base_vel_m_s,
        t_latch_s,
        phidot_latch_rad_s,
        latch_group,
        reward=None,
    ) -> None:
        """Log control step k ending at t_s; arrays over all rings: (R, N) per section, (R, motors)
        motor tensions [N] (of the step just done), (R, 2) vertical 0; the latch record as the
        RingState keeps it."""
        from kernels import ring

        sel = self._sel
        pick = lambda a, dt=np.float64: np.asarray(a, dtype=dt).reshape(-1, *np.shape(a)[1:])[sel]  # noqa: E731
        phi, phidot = pick(phi_rad), pick(phidot_rad_s)
        mode, tension = pick(hinge_mode, np.int32), pick(tension_n)
        motor_tension = pick(motor_tension_n)
        pos, vel = pick(base_pos_m).reshape(-1, 2), pick(base_vel_m_s).reshape(-1, 2)
        rew = None if reward is None else np.asarray(reward, dtype=np.float64).reshape(-1)[sel]
        latched = mode == ring.MODE_LATCHED
        events = []
        if self._prev_mode is not None:
            new = latched & (self._prev_mode != ring.MODE_LATCHED)
            if new.any():
                t_l, v_l, grp = pick(t_latch_s), pick(phidot_latch_rad_s), pick(latch_group, np.int32)
                events = [(j, s, t_l[j, s], v_l[j, s], grp[j, s]) for j, s in zip(*np.nonzero(new))]
        self._prev_mode = mode
        ends = ring.ring_rod_endpoints(self.geometry, self.params, phi, pos)  # (E, 7N, 2, 3)
        colors = MODE_COLORS[np.clip(mode, 0, 2)][:, self._section_of_rod]
        colors[:, self._vertical] = VERTICAL_COLOR
        scenes = self._scene.encode(ends, colors, t_s, self.frame_ids)
        t_max = self.params.tension_max_n
        t_ns = _ns(t_s)
        with _sigint_held():
            self._write_transforms(t_s)
            for j, env in enumerate(self.env_ids):
                self._write(f"/env{env}/scene", t_ns, scenes[j])
                msg = RingState(
                    t_s=float(t_s),
                    step=int(k),
                    env=env,
                    phi_rad=phi[j].tolist(),
                    phidot_rad_s=phidot[j].tolist(),
                    phi_deg=np.degrees(phi[j]).tolist(),
                    tension_n=tension[j].tolist(),
                    hinge_mode=mode[j].tolist(),
                    latched=latched[j].tolist(),
                    sections_latched=int(latched[j].sum()),
                    motor_command=(motor_tension[j] / t_max).tolist(),
                    motor_tension_n=motor_tension[j].tolist(),
                    base_pos_m=pos[j].tolist(),
                    base_vel_m_s=vel[j].tolist(),
                )
                if rew is not None:
                    msg.reward = float(rew[j])
                self._write(f"/env{env}/state", t_ns, msg.SerializeToString())
            for j, s, t_l, v_l, grp in events:
                self._latch_event(t_l, self.env_ids[j], int(s), v_l, grp, k)
            self._after_step()
