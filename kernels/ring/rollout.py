"""One ring open loop under a motor-tension schedule (docs/model.md section 2.19), as
`truss-rollout --structure ring` runs it."""

import numpy as np
import warp as wp

from kernels.geometry import SectionGeometry, sample_per_step
from kernels.ring.model import make_ring_control, make_ring_model, make_ring_state, ring_step, tension_from_command
from kernels.ring.params import MODE_LATCHED, RingParams


def tension_per_step(times_s, tension_n, control_dt_s: float, tension_max_n: float, num_motors: int = 1) -> np.ndarray:
    """The motor tension in force at the start of every control step, shape (steps, motors).

    Rows (t_s, tension_n) hold from each row's time to the next; the first row is at t = 0 and
    the last row's time ends the schedule. tension_n is (rows,) (every motor alike) or
    (rows, motors), each in [0, T_max].
    """
    t = np.asarray(times_s, dtype=np.float64)
    tens = np.asarray(tension_n, dtype=np.float64)
    if tens.ndim == 1:
        tens = np.repeat(tens[:, None], num_motors, axis=1)
    if t.ndim != 1 or t.size < 2 or tens.shape != (t.size, num_motors):
        raise ValueError(
            f"the schedule needs >= 2 rows of t_s and {num_motors} tension(s), got "
            f"t_s {t.shape} and tension_n {np.shape(tension_n)}"
        )
    if not np.all(np.isfinite(t)) or t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise ValueError(f"t_s must start at 0 and increase, got {t.tolist()[:6]}")
    bad = ~np.isfinite(tens) | (tens < 0.0) | (tens > tension_max_n)
    if bad.any():
        raise ValueError(
            f"tension_n must lie in [0, {tension_max_n:g}] N (a cable can only pull, "
            f"up to T_max), got {float(tens[bad][0])!r}"
        )
    return sample_per_step(t, tens, control_dt_s)


def ring_rollout(
    geometry: SectionGeometry,
    params: RingParams,
    times_s,
    tension_n,
    friction_nms=None,
    phi0_rad=None,
    device: str = "cpu",
    dtype=wp.float64,
    on_state=None,
) -> dict:
    """One ring, open loop, under a motor-tension schedule (see tension_per_step).

    Returns, one row per control step boundary from t = 0 (steps + 1 rows): t_s, phi_rad,
    phidot_rad_s, hinge_mode (rows, N), tension_n (rows, N: the cable tension at each section in
    force from that row's time; the last row repeats the one before); per section t_latch_s,
    phidot_latch_rad_s (NaN if unlatched) and latch_group (-1); the works at the end [J].
    `on_state(step, state, control)`, if given, is called at t = 0 and after every step (logging).
    """
    per_step = tension_per_step(times_s, tension_n, geometry.control_dt_s, params.tension_max_n, params.num_motors)
    model = make_ring_model(geometry, params, 1, friction_nms, dtype=dtype, device=device)
    if phi0_rad is not None and np.ndim(phi0_rad) > 0:  # one angle per section
        phi0_rad = np.asarray(phi0_rad, dtype=np.float64).reshape(1, -1)
    state = make_ring_state(model, phi0_rad)
    control = make_ring_control(model)
    steps = per_step.shape[0]
    n = params.sections
    rows = {name: np.empty((steps + 1, n)) for name in ("phi_rad", "phidot_rad_s", "tension_n")}
    rows["hinge_mode"] = np.zeros((steps + 1, n), dtype=np.int32)
    rows["phi_rad"][0] = state.phi_rad.numpy()[0]
    rows["phidot_rad_s"][0] = 0.0
    if on_state is not None:
        on_state(0, state, control)
    for s in range(steps):
        # through the normalized command a = T / T_max, as an env applies it (the same tensions to the bit)
        command = per_step[s] / params.tension_max_n
        control.tension_n.assign(tension_from_command(command, params.tension_max_n, dtype).reshape(1, -1))
        ring_step(model, state, control)
        rows["tension_n"][s] = state.tension_n.numpy()[0]
        rows["phi_rad"][s + 1] = state.phi_rad.numpy()[0]
        rows["phidot_rad_s"][s + 1] = state.phidot_rad_s.numpy()[0]
        rows["hinge_mode"][s + 1] = state.hinge_mode.numpy()[0]
        if on_state is not None:
            on_state(s + 1, state, control)
    rows["tension_n"][steps] = rows["tension_n"][steps - 1] if steps else 0.0
    latched = state.hinge_mode.numpy()[0] == MODE_LATCHED
    t_latch = np.where(latched, state.t_latch_s.numpy()[0], np.nan)
    v_latch = np.where(latched, state.phidot_latch_rad_s.numpy()[0], np.nan)
    return {
        "t_s": np.arange(steps + 1) * geometry.control_dt_s,
        **rows,
        "t_latch_s": t_latch,
        "phidot_latch_rad_s": v_latch,
        "latch_group": state.latch_group.numpy()[0].copy(),
        "motor_work_j": float(state.motor_work_j.numpy()[0]),
        "hinge_work_j": float(state.hinge_work_j.numpy()[0]),
        "friction_loss_j": float(state.friction_loss_j.numpy()[0]),
        "impact_loss_j": float(state.impact_loss_j.numpy()[0]),
    }
