"""The wire side of the MCAP logs: the project's protobuf messages (built at run time, no protoc
step), foxglove message bytes for the scene and the frame transforms, and the file's identity
(MCAP_MAGIC, the package versions recorded in every log).

The bulk of a scene (one CylinderPrimitive per rod, one Point3 per rod end) is written from
fixed-layout record templates filled by numpy, with no per-field Python.

protobuf and the foxglove schemas are imported when a message is first built, so that a
command that logs nothing never loads them.
"""

from __future__ import annotations

import importlib
import struct
import sys
from importlib.metadata import PackageNotFoundError, version

import numpy as np

MCAP_MAGIC = b"\x89MCAP0\r\n"
PRIMITIVES = ("cylinders", "lines")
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


def to_ns(t_s: float) -> int:
    """A log time: simulation time [s] in ns."""
    return int(round(float(t_s) * 1e9))


def foxglove_class(name: str):
    """The foxglove_schemas_protobuf message class `name` (e.g. "SceneUpdate")."""
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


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
        secs, nanos = divmod(to_ns(t_s), 1_000_000_000)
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


def frame_transforms(t_s: float, frame_ids, offsets_m) -> bytes:
    """foxglove.FrameTransforms bytes: world -> each frame, translated by its offset along x."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
    from google.protobuf.timestamp_pb2 import Timestamp

    secs, nanos = divmod(to_ns(t_s), 1_000_000_000)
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
            for frame, x in zip(frame_ids, offsets_m)
        ]
    )
    return msg.SerializeToString()


def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for name in _VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out
