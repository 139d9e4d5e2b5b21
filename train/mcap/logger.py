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
state messages by re-running that one step with the project's kernel (train.mcap.replay).
`truss-mcap summary` does so; so do SectionLogger's latch events (a section's frame carries no
latch record), while RingLogger's take the ring frame's own record.

Each logger has one method, `on_step(frame)` with an envs.frames.StepFrame, to be called at t = 0
and after every control step: it fits every producer's `on_step` callback.

In Foxglove: a 3D panel shows the scene (display frame "world"); a Plot panel takes paths such
as `/env0/state.phi_rad` or, for the ring, `/env0/state.phi_rad[3]`. The shipped layouts
(assets/foxglove/, docs/mcap-foxglove.md) show env 0.

Metadata records: "config" (structure, geometry, ring parameters, sim dtype and device, the
command's own items, seed), "friction" (per logged env [N m s]), "envs" (ids, frames, offsets),
"versions" (packages), any mapping the caller passes (e.g. "policy": path, sha256), and last
"foxglove": the structure's Foxglove layout (assets/foxglove/section.json or ring.json), whose
bytes the file also carries as the attachment foxglove-layout.json (train/mcap/layout.py).

The file is chunked (zstd) and the chunk in progress is finished and flushed to disk at least
every `flush_interval_s` of wall time: a run killed outright leaves a file whose complete chunks a
linear reader (mcap's NonSeekingReader) still reads, only the summary section is missing. SIGINT
during a write is held until the write is done, so an interrupted run closes (`close()` in a
finally) a complete file with everything logged up to the interruption.

The mcap writer and protobuf are imported when a logger opens, the kernels when it opens or
logs a step: a command that logs nothing never loads them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import threading
import time
from pathlib import Path

import numpy as np

from train.mcap.layout import ATTACHMENT_NAME, MEDIA_TYPE, METADATA_NAME, layout_record
from train.mcap.replay import check_dtype, section_latch_in_step
from train.mcap.wire import (
    PRIMITIVES,
    LatchEvent,
    RingState,
    SceneEncoder,
    SectionState,
    foxglove_class,
    frame_transforms,
    package_versions,
    to_ns,
)

FLUSH_INTERVAL_S = 1.0
CHUNK_SIZE_BYTES = 1 << 20
SECTION_SPACING_M = 1.0  # the bay is at most 2a = 0.58 m wide

# Display only: the outer diameters of Table 1 (verticals use the horizontal tube).
TUBE_M = 0.012
DIAGONAL_TUBE_M = 0.010
SECTION_ROD_DIAMETERS_M = (TUBE_M,) * 6 + (DIAGONAL_TUBE_M,) * 2  # kernels.section.ROD_NAMES
RING_ROD_DIAMETERS_M = (TUBE_M,) * 5 + (DIAGONAL_TUBE_M,) * 2  # kernels.ring.RING_ROD_NAMES

# RGBA by hinge mode (kernels.ring: 0 free, 1 latched, 2 at the fold stop); verticals in grey.
MODE_COLORS = np.array([[0.95, 0.55, 0.10, 1.0], [0.20, 0.75, 0.30, 1.0], [0.85, 0.20, 0.20, 1.0]])
VERTICAL_COLOR = np.array([0.60, 0.60, 0.65, 1.0])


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
class LoggerBase:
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
                library=f"truss-deploy train.mcap; {LIBRARY_IDENTIFIER} mcap-protobuf-support/{mcap_protobuf_version}",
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
            layout, layout_bytes = layout_record(config["structure"])
            meta[METADATA_NAME] = layout
            for name, data in meta.items():
                self._writer.add_metadata(name, data)
            self._writer.add_attachment(
                create_time=0, log_time=0, name=ATTACHMENT_NAME, media_type=MEDIA_TYPE, data=layout_bytes
            )
            self._schemas, self._channels = {}, {}
            self._register("/tf", foxglove_class("FrameTransforms"))
            self._register("/latch", LatchEvent)
            for i in self.env_ids:
                self._register(f"/env{i}/scene", foxglove_class("SceneUpdate"))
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
        self._write("/tf", to_ns(t_s), frame_transforms(t_s, self.frame_ids, self.offsets_m))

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
        self._write("/latch", to_ns(t), msg.SerializeToString())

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


def _geometry_json(geometry) -> str:
    return json.dumps(dataclasses.asdict(geometry))


class SectionLogger(LoggerBase):
    """Streams section deployments (kernels.section) of the envs `env_ids` to an MCAP file.

    frictions: the friction of every env [N m s] (indexed by env). `on_step(frame)` (a section
    envs.frames.StepFrame) must be called at t = 0 and after every control step: it is the
    callback of envs.evaluate.evaluate and train.commands.truss_rollout.rollout_section. sim_dtype / sim_device:
    those of the simulation, for re-running the latch step (exact on the same device and dtype).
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
        check_dtype(sim_dtype)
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

    def on_step(self, frame) -> None:
        """Log a section frame (envs.frames.StepFrame): arrays over all envs, the torque of the step just done."""
        from kernels.section import rod_endpoints

        sel = self._sel
        phi = np.asarray(frame.phi_rad, dtype=np.float64).reshape(-1)[sel]
        phidot = np.asarray(frame.phidot_rad_s, dtype=np.float64).reshape(-1)[sel]
        torque = np.asarray(frame.torque_nm, dtype=np.float64).reshape(-1)[sel]
        done = np.asarray(frame.latched, dtype=bool).reshape(-1)[sel]
        rew = None if frame.reward is None else np.asarray(frame.reward, dtype=np.float64).reshape(-1)[sel]
        k, t_s = int(frame.k), frame.t_s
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
        t_ns = to_ns(t_s)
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


class RingLogger(LoggerBase):
    """Streams ring deployments (kernels.ring) of the rings `env_ids` to an MCAP file.

    Rod endpoints come from kernels.ring.ring_rod_endpoints (the closure is what the simulator
    keeps: vertical N is vertical 0). frictions: per ring, (R,), (R, N) or (R, N, 3) [N m s] as
    make_ring_model takes them. Call `on_step(frame)` (a ring envs.frames.StepFrame, e.g.
    envs.frames.ring_frame of the kernel's state) at t = 0 and after every control step.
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
        check_dtype(sim_dtype)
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

    def on_step(self, frame) -> None:
        """Log a ring frame (envs.frames.StepFrame): arrays over all rings, (R, N) per section, (R, motors)
        motor tensions [N] (of the step just done), (R, 2) vertical 0; the latch record as the RingState keeps it."""
        from kernels import ring

        sel = self._sel
        pick = lambda a, dt=np.float64: np.asarray(a, dtype=dt).reshape(-1, *np.shape(a)[1:])[sel]  # noqa: E731
        k, t_s = int(frame.k), frame.t_s
        phi, phidot = pick(frame.phi_rad), pick(frame.phidot_rad_s)
        mode, tension = pick(frame.hinge_mode, np.int32), pick(frame.tension_n)
        motor_tension = pick(frame.motor_tension_n)
        pos, vel = pick(frame.base_pos_m).reshape(-1, 2), pick(frame.base_vel_m_s).reshape(-1, 2)
        rew = None if frame.reward is None else np.asarray(frame.reward, dtype=np.float64).reshape(-1)[sel]
        latched = pick(frame.latched, bool)
        events = []
        if self._prev_mode is not None:
            new = latched & (self._prev_mode != ring.MODE_LATCHED)
            if new.any():
                t_l, v_l = pick(frame.t_latch_s), pick(frame.phidot_latch_rad_s)
                grp = pick(frame.latch_group, np.int32)
                events = [(j, s, t_l[j, s], v_l[j, s], grp[j, s]) for j, s in zip(*np.nonzero(new))]
        self._prev_mode = mode
        ends = ring.ring_rod_endpoints(self.geometry, self.params, phi, pos)  # (E, 7N, 2, 3)
        colors = MODE_COLORS[np.clip(mode, 0, 2)][:, self._section_of_rod]
        colors[:, self._vertical] = VERTICAL_COLOR
        scenes = self._scene.encode(ends, colors, t_s, self.frame_ids)
        t_max = self.params.tension_max_n
        t_ns = to_ns(t_s)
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
