"""Kernel re-runs: the latch inside a control step, recomputed from the state logged at its start.

A state message carries the whole state the simulator steps from, so re-running that one step
with the project's kernel (kernels.section, kernels.ring) gives the simulator's own sub-step
latch time and velocity: exact on the same device and dtype. `truss-mcap summary` does so from
two consecutive state messages; so do SectionLogger's latch events.

Warp and the kernels are imported when a latch is re-run.
"""

from __future__ import annotations

import math

import numpy as np

_NP_DTYPES = {"float32": np.float32, "float64": np.float64}


def check_dtype(name: str) -> None:
    if name not in _NP_DTYPES:
        raise ValueError(f"sim dtype must be float32 or float64, got {name!r}")


def _warp_dtype(name: str):
    import warp as wp

    check_dtype(name)
    return {"float32": wp.float32, "float64": wp.float64}[name]


def section_latch_in_step(
    geometry, friction_nms, k_end, phi_rad, phidot_rad_s, torque_nm, dtype: str = "float64", device: str = "cpu"
) -> tuple[np.ndarray, np.ndarray]:
    """(latch time [s], latch velocity [rad/s]) of sections that latch in control step k_end (from
    t = (k_end - 1) dt to k_end dt), re-run from the state at its start under the step's torque
    with kernels.section; NaN where it does not latch. Arguments are arrays over the envs."""
    from kernels import quiet_warp

    quiet_warp()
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
    from kernels import quiet_warp

    quiet_warp()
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
