"""Independent multibody reference of one section in Newton (docs/model.md section 4.1).

The section is built from eight rigid rods and their joints, not from the reduced
one-degree-of-freedom equation of `kernels.section`, and simulated with Newton's `SolverSteel`:

- the left vertical is the world (it is fixed); the right vertical slides on a prismatic joint
  along x;
- the top and bottom V: a z-revolute at the left vertical, the middle hinge (z-revolute), and a
  loop-closing z-revolute at the right vertical;
- the diagonal V: a universal joint at A0 (a D6 joint with angular axes [y, fold]), the middle
  hinge (revolute about the fold axis), and a loop-closing ball joint at B1 (the universal
  joint's fourth constraint there is implied by the tree).

The eight tree joints form one articulation; the three loop-closing joints stay out of it, since
Steel closes loops only with joints outside the tree. Every actuated, damped or limited hinge
(the three middle hinges) is a tree joint, because loop closures ignore torques, damping and
limits. The joint frames are built at the phi0 pose, so `joint_q = 0` is the assembled
initial state, and the middle hinges' axes are signed so that their coordinates grow as the
section opens: the top V's middle hinge reads phi - phi0.

The latch is the middle hinges' upper joint limit (phi = phi_d, psi = psi(phi_d)), enforced by
Steel's unilateral limit rows: the hinge stops dead, as the reduced model's plastic latch.
Steel integrates in float32 with symplectic Euler, first order: its phi leads the reduced
model's by about dt/2 * phidot (3e-4 to 9e-4 rad at dt = 5e-4 s on tests/physics/test_section_newton.py's
schedule), its latch time agrees to about 1 ms and the loops stay closed to 2e-6 m.

`add_section_rods` places the same six V rods between any two vertical bodies, in any frame;
the ring reference (kernels/newton_ring.py) builds on it and on `run_schedule`.
"""

from __future__ import annotations

import math

import newton
import numpy as np
import warp as wp

from kernels import quiet_warp
from kernels.geometry import SectionGeometry

quiet_warp()

# Spin inertia of every rod about its own axis [kg m^2]: the thin-rod model has none, but Newton's
# finalize raises inertias below about 1e-10 to 1e-6 on all axes; 1e-8 changes M by < 1e-5 of it.
SPIN_INERTIA_KG_M2 = 1.0e-8

# Tolerance [rad] below phi_d at which the limit row counts as engaged (latched).
LATCH_TOL_RAD = 1.0e-5

# Near straight the three Vs nearly decouple and small closure errors become large angle errors
# (docs/model.md section 4.1): the multibody's hinge rate is read as a latch velocity only this far
# [rad] below phi_d.
EARLY_LATCH_RAD = 0.05

# Steel makes a row of every finite joint limit each step, and the builder stores "no limit" as
# +/-1e10: a limit gets its row only within this distance [rad or m], far more than one step's travel.
LIMIT_ROW_GAP = 0.1


def _rod_inertia(mass_kg: float, p: np.ndarray, q: np.ndarray) -> wp.mat33:
    """Thin-rod inertia about the centre in world-aligned axes: m L^2 / 12 transverse, spin on the axis."""
    d = q - p
    length = float(np.linalg.norm(d))
    u = d / length
    transverse = mass_kg * length * length / 12.0
    inertia = transverse * (np.eye(3) - np.outer(u, u)) + SPIN_INERTIA_KG_M2 * np.outer(u, u)
    return wp.mat33(*inertia.ravel().tolist())


def _tf(p) -> wp.transform:
    return wp.transform(wp.vec3(*[float(x) for x in p]), wp.quat_identity())


def section_points(geometry: SectionGeometry, phi_rad: float) -> dict[str, np.ndarray]:
    """Joint points of the section at fold angle phi [m]: A0, B0, A1, B1, Ht, Hb, Hd (docs/model.md section 1.1)."""
    a, b, h = geometry.horizontal_half_m, geometry.diagonal_half_m, geometry.height_m
    w = 2.0 * a * math.sin(0.5 * phi_rad)
    hy = -a * math.cos(0.5 * phi_rad)
    dy = -math.sqrt(b * b - (w * w + h * h) / 4.0)
    v = lambda x, y, z: np.array([x, y, z], dtype=np.float64)  # noqa: E731
    return {
        "A0": v(0.0, 0.0, 0.0),
        "B0": v(0.0, 0.0, h),
        "A1": v(w, 0.0, 0.0),
        "B1": v(w, 0.0, h),
        "Ht": v(w / 2, hy, h),
        "Hb": v(w / 2, hy, 0.0),
        "Hd": v(w / 2, dy, h / 2),
    }


def psi_rad(geometry: SectionGeometry, phi_rad: float) -> float:
    """Interior angle of the diagonal V at fold angle phi: psi = 2 asin(d / 2b)."""
    w = 2.0 * geometry.horizontal_half_m * math.sin(0.5 * phi_rad)
    d = math.hypot(w, geometry.height_m)
    return 2.0 * math.asin(d / (2.0 * geometry.diagonal_half_m))


def add_section_rods(
    builder,
    geometry: SectionGeometry,
    phi0_rad: float,
    friction_nms,
    left: tuple[int, np.ndarray],
    right: tuple[int, np.ndarray],
    rotation: np.ndarray | None = None,
    origin_m: np.ndarray | None = None,
    phi_min_rad: float | None = None,
) -> dict:
    """Add the six V rods of one section at the phi0 pose between two vertical bodies.

    The section's own frame (docs/model.md section 1.1: x along the bay, y radial toward the ring axis,
    z up, left vertical at the origin) is placed in the world by `rotation` and `origin_m`.
    `left` and `right` are (body, body origin in the world [m]) of the two verticals, body -1
    with origin 0 for the world. Every body keeps world-aligned axes, so its joint frames are
    plain offsets. `friction_nms` is one value or (top, diagonal, bottom), the cable's order. The middle hinges'
    upper limits are the latch and, with `phi_min_rad`, their lower limits the fold stop.

    Returns a dict: "tree", the seven tree joints, in order; "middle", the joint index of each
    V's middle hinge ("top", "bottom", "diagonal"), whose coordinate is phi - phi0 or
    psi - psi0; "closures", a function that adds the three loop-closing joints at the right
    vertical, to call after `add_articulation`.
    """
    g = geometry
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    o = np.zeros(3) if origin_m is None else np.asarray(origin_m, dtype=np.float64)
    P = {k: o + R @ v for k, v in section_points(g, phi0_rad).items()}
    m_h, m_d = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg
    friction = np.broadcast_to(np.asarray(friction_nms, dtype=np.float64), (3,))
    inf = math.inf
    q_upper = {"phi": g.phi_latch_rad - phi0_rad, "psi": psi_rad(g, g.phi_latch_rad) - psi_rad(g, phi0_rad)}
    q_lower = {"phi": -inf, "psi": -inf}
    if phi_min_rad is not None:
        q_lower = {"phi": phi_min_rad - phi0_rad, "psi": psi_rad(g, phi_min_rad) - psi_rad(g, phi0_rad)}
    z_axis = R @ np.array([0.0, 0.0, 1.0])
    y_axis = R @ np.array([0.0, 1.0, 0.0])
    (left_body, left_o), (right_body, right_o) = left, right

    def rod(p, q, mass, label):
        c = 0.5 * (P[p] + P[q])
        body = builder.add_link(xform=_tf(c), mass=mass, inertia=_rod_inertia(mass, P[p], P[q]), label=label)
        return body, c

    def at(point, body_origin):
        return _tf(P[point] - body_origin)

    # Hinges with no latch and no fold stop are free.
    free = dict(limit_lower=-inf, limit_upper=inf)

    def middle_hinge(angle, c):
        return dict(limit_lower=q_lower[angle], limit_upper=q_upper[angle], damping=float(c))

    tree, middle, closing = [], {}, []
    for i, (name, p0, hinge_pt, p1) in ((0, ("top", "B0", "Ht", "B1")), (2, ("bottom", "A0", "Hb", "A1"))):
        lo, lc = rod(p0, hinge_pt, m_h, f"{name}_left")
        hi, hc = rod(hinge_pt, p1, m_h, f"{name}_right")
        tree.append(
            builder.add_joint_revolute(
                left_body, lo, parent_xform=at(p0, left_o), child_xform=at(p0, lc), axis=wp.vec3(*z_axis), **free
            )
        )
        # The interior angle grows as the relative rotation about +z shrinks: axis -z gives q = phi - phi0.
        middle[name] = builder.add_joint_revolute(
            lo,
            hi,
            parent_xform=at(hinge_pt, lc),
            child_xform=at(hinge_pt, hc),
            axis=wp.vec3(*-z_axis),
            **middle_hinge("phi", friction[i]),
        )
        tree.append(middle[name])
        closing.append((hi, hc, p1))

    # Diagonal V: its plane is spanned by the chord A0-B1 and y; the fold axis is its normal.
    chord = P["B1"] - P["A0"]
    fold = np.cross(y_axis, chord / np.linalg.norm(chord))
    fold /= np.linalg.norm(fold)
    lower, loc = rod("A0", "Hd", m_d, "diagonal_lower")
    upper, upc = rod("Hd", "B1", m_d, "diagonal_upper")
    # Universal joint: first axis y fixed in the vertical, second the fold axis carried by it.
    dof = newton.ModelBuilder.JointDofConfig
    tree.append(
        builder.add_joint_d6(
            left_body,
            lower,
            parent_xform=at("A0", left_o),
            child_xform=at("A0", loc),
            angular_axes=[dof(axis=wp.vec3(*y_axis), **free), dof(axis=wp.vec3(*fold), **free)],
        )
    )
    # The relative rotation of the halves about chord x y is pi - psi: the axis y x chord gives q = psi - psi0.
    middle["diagonal"] = builder.add_joint_revolute(
        lower,
        upper,
        parent_xform=at("Hd", loc),
        child_xform=at("Hd", upc),
        axis=wp.vec3(*fold),
        **middle_hinge("psi", friction[1]),
    )
    tree.append(middle["diagonal"])

    def closures():
        for body, centre, point in closing:
            builder.add_joint_revolute(
                right_body, body, parent_xform=at(point, right_o), child_xform=at(point, centre), axis=wp.vec3(*z_axis)
            )
        builder.add_joint_ball(right_body, upper, parent_xform=at("B1", right_o), child_xform=at("B1", upc))

    return dict(tree=tree, middle=middle, closures=closures)


def add_section(builder, geometry: SectionGeometry, phi0_rad: float, friction_nms: float) -> dict[str, int]:
    """Add one section at the phi0 pose to `builder`: the left vertical is the world, the right
    one slides on a prismatic joint along x. Returns the middle hinges (see `add_section_rods`)."""
    g = geometry
    w0 = float(g.width_m(phi0_rad))
    vr_c = np.array([w0, 0.0, 0.5 * g.height_m])
    vr = builder.add_link(
        xform=_tf(vr_c),
        mass=g.vertical_mass_kg,
        label="vertical_right",
        inertia=_rod_inertia(g.vertical_mass_kg, vr_c - [0, 0, g.height_m / 2], vr_c + [0, 0, g.height_m / 2]),
    )
    guide = builder.add_joint_prismatic(
        -1,
        vr,
        parent_xform=_tf(vr_c),
        child_xform=_tf((0, 0, 0)),
        axis=wp.vec3(1.0, 0.0, 0.0),
        limit_lower=-math.inf,
        limit_upper=math.inf,
    )
    rods = add_section_rods(builder, g, phi0_rad, friction_nms, left=(-1, np.zeros(3)), right=(vr, vr_c))
    builder.add_articulation([guide, *rods["tree"]], label="section")
    rods["closures"]()
    return rods["middle"]


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by Warp quaternions q (..., 4), stored (x, y, z, w)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def loop_closure_gap_m(model, state) -> np.ndarray:
    """Distance between the parent and child anchors of every loop-closing joint [m], shape (worlds, loops)."""
    loop = np.nonzero(model.joint_articulation.numpy() < 0)[0]
    # A world-parented closure (body -1) reads the identity pose appended last.
    body_q = np.vstack([state.body_q.numpy().astype(np.float64), [0, 0, 0, 0, 0, 0, 1]])
    ends = []
    for bodies, frames in ((model.joint_parent, model.joint_X_p), (model.joint_child, model.joint_X_c)):
        bq = body_q[bodies.numpy()[loop]]
        x = frames.numpy().astype(np.float64)[loop]
        ends.append(bq[:, :3] + _quat_rotate(bq[:, 3:], x[:, :3]))
    return np.linalg.norm(ends[0] - ends[1], axis=-1).reshape(model.world_count, -1)


def run_schedule(
    model,
    middle: np.ndarray,
    phi0_rad: np.ndarray,
    phi_latch_rad: float,
    torque_nm_per_step: np.ndarray,
    control_dt_s: float,
    dt_s: float,
    stop_when: str = "all",
    observe=None,
    **solver_kwargs,
) -> dict:
    """Step a Newton model of sections under piecewise-constant middle-hinge torques and record phi.

    `middle` (units, 3) holds each section's (top, diagonal, bottom) middle-hinge joints, phi0_rad
    (units,) their start angle and torque_nm_per_step (units, steps) the torque [N m] at all three,
    or (units, 3, steps) one per hinge.
    phi is read from the top V's middle hinge. `stop_when` is "all" (every section latched),
    "first" (any latched) or "never"; later samples then read phi_d, 0. `observe(state)` is called
    at every control instant. The solver is `SolverSteel` with joint limits on.
    """
    substeps = int(round(control_dt_s / dt_s))
    if substeps < 1 or abs(substeps * dt_s - control_dt_s) > 1e-9 * control_dt_s:
        raise ValueError(f"dt_s = {dt_s} must divide the control period {control_dt_s} s")
    if stop_when not in ("all", "first", "never"):
        raise ValueError(f"stop_when must be 'all', 'first' or 'never', got {stop_when!r}")
    units, num_steps = torque_nm_per_step.shape[0], torque_nm_per_step.shape[-1]
    q_start, qd_start = model.joint_q_start.numpy(), model.joint_qd_start.numpy()
    top_q, top_qd, hinge_dofs = q_start[middle[:, 0]], qd_start[middle[:, 0]], qd_start[middle]
    # The latch is the top or bottom V reaching its limit. The diagonal's own limit engages a few
    # ms early: near straight psi is 78 rad per metre of width, and Steel's 12 PGS iterations leave
    # the loops ~1e-5 m of give under the latch impulse (48 iterations halve the lead).
    phi_q = q_start[middle[:, [0, 2]]]
    phi_upper = model.joint_limit_upper.numpy()[hinge_dofs[:, [0, 2]]]

    kw = dict(joint_limit_activation_gap=LIMIT_ROW_GAP, **solver_kwargs)
    solver = newton.solvers.SolverSteel(model, **{**kw, "enable_joint_limits": True})
    s0, s1 = model.state(), model.state()
    control = model.control()
    joint_f = np.zeros(model.joint_dof_count, dtype=np.float32)

    phi_d = phi_latch_rad
    phi = np.full((units, num_steps + 1), phi_d)
    phidot = np.zeros((units, num_steps + 1))
    phi[:, 0] = phi0_rad
    t_latch = np.full(units, -1.0)
    phi_early, phidot_early = phi0_rad.copy(), np.zeros(units)
    q, qd = phi0_rad.copy(), np.zeros(units)
    if observe is not None:
        observe(s0)
    for k in range(num_steps):
        joint_f[hinge_dofs] = np.maximum(torque_nm_per_step[..., k], 0.0).reshape(units, -1)
        control.joint_f.assign(joint_f)
        for s in range(substeps):
            solver.step(s0, s1, control, None, dt_s)
            s0, s1 = s1, s0
            q_prev, qd_prev = q, qd
            joint_q = s0.joint_q.numpy()
            q, qd = joint_q[top_q] + phi0_rad, s0.joint_qd.numpy()[top_qd]
            early = (t_latch < 0.0) & (q <= phi_d - EARLY_LATCH_RAD)
            phi_early[early], phidot_early[early] = q[early], qd[early]
            newly = (t_latch < 0.0) & (joint_q[phi_q] >= phi_upper - LATCH_TOL_RAD).any(axis=1)
            if newly.any():
                # The limit row stops the hinge inside this step: place the crossing on the
                # free motion from the previous state.
                frac = np.clip((phi_d - q_prev) / np.maximum(qd_prev * dt_s, 1e-30), 0.0, 1.0)
                t_latch[newly] = ((k * substeps + s + frac) * dt_s)[newly]
        phi[:, k + 1], phidot[:, k + 1] = q, qd
        if observe is not None:
            observe(s0)
        latched = t_latch >= 0.0
        if (stop_when == "all" and latched.all()) or (stop_when == "first" and latched.any()):
            break
    return dict(
        t_s=control_dt_s * np.arange(num_steps + 1),
        phi_rad=phi,
        phidot_rad_s=phidot,
        t_latch_s=t_latch,
        phi_early_rad=phi_early,
        phidot_early_rad_s=phidot_early,
    )


def simulate_section_newton(
    geometry: SectionGeometry,
    torque_nm_per_step,
    friction_nms=0.0,
    phi0_rad=None,
    dt_s: float = 5.0e-4,
    stop_when: str = "all",
    device: str = "cpu",
    **solver_kwargs,
) -> dict:
    """Simulate sections from rest under piecewise-constant torque schedules, one Newton world each.

    Args:
        geometry: the section.
        torque_nm_per_step: torque at each of the three V middle hinges [N m], one value per
            control period (geometry.control_dt_s), shape (steps,) or (worlds, steps); negative
            values act as zero (the cable only pulls).
        friction_nms: viscous friction c at each V hinge [N m s], scalar or one per world.
        phi0_rad: initial fold angle [rad] (default: the geometry's phi0), scalar or one per world.
        dt_s: Newton time step [s]; it must divide the control period.
        stop_when: "all" stops once every world has latched, "first" once one has, "never" runs
            the whole schedule; later samples read phi_d, 0.
        solver_kwargs: passed on to `SolverSteel` (joint limits are always on).

    Returns:
        dict of numpy arrays:
        - t_s (steps + 1,): the control instants, from 0;
        - phi_rad, phidot_rad_s (worlds, steps + 1): phi and its rate at those instants, read from
          the top V's middle hinge;
        - t_latch_s (worlds,): latch time (-1 if none), the crossing of phi_d placed on the free
          motion of the step in which the top or bottom V's limit row stopped its hinge;
        - phi_early_rad, phidot_early_rad_s (worlds,): the last substep's phi and rate with
          phi_d - phi >= EARLY_LATCH_RAD, the multibody's reliable latch-velocity reading;
        - closure_gap_m (worlds,): the largest anchor gap of the loop-closing joints, sampled at
          the control instants.
    """
    g = geometry
    torque = np.atleast_2d(np.asarray(torque_nm_per_step, dtype=np.float64))
    num_worlds = torque.shape[0]
    friction = np.broadcast_to(np.asarray(friction_nms, dtype=np.float64), (num_worlds,))
    phi0 = np.broadcast_to(
        np.asarray(g.phi0_rad if phi0_rad is None else phi0_rad, dtype=np.float64), (num_worlds,)
    ).copy()
    if not (np.all(friction >= 0.0) and np.all((phi0 > 0.0) & (phi0 < g.phi_latch_rad))):
        raise ValueError("friction_nms must be >= 0 and phi0_rad inside (0, phi_d)")

    builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    middle = []
    for i in range(num_worlds):
        joint_offset = builder.joint_count
        world = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        local = add_section(world, g, float(phi0[i]), float(friction[i]))
        builder.add_world(world)
        middle.append([joint_offset + local[k] for k in ("top", "diagonal", "bottom")])
    model = builder.finalize(device=device)

    gap = np.zeros(num_worlds)

    def observe(state):
        gap[:] = np.maximum(gap, loop_closure_gap_m(model, state).max(axis=1))

    out = run_schedule(
        model,
        np.asarray(middle),
        phi0,
        g.phi_latch_rad,
        torque,
        g.control_dt_s,
        dt_s,
        stop_when,
        observe,
        **solver_kwargs,
    )
    return {**out, "closure_gap_m": gap}
