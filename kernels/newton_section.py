"""Independent multibody reference of one section in Newton (MODEL.md section 4).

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
model's by about dt/2 * phidot (3e-4 to 9e-4 rad at dt = 5e-4 s on tests/test_section_newton.py's
schedule), its latch time agrees to about 1 ms and the loops stay closed to 2e-6 m.
"""

from __future__ import annotations

import math

import newton
import numpy as np
import warp as wp

from kernels.geometry import SectionGeometry

# Spin inertia of every rod about its own axis [kg m^2]: the thin-rod model has none, but Newton's
# finalize raises inertias below about 1e-10 to 1e-6 on all axes; 1e-8 changes M by < 1e-5 of it.
SPIN_INERTIA_KG_M2 = 1.0e-8

# Tolerance [rad] below phi_d at which the limit row counts as engaged (latched).
LATCH_TOL_RAD = 1.0e-5

# Near straight the three Vs nearly decouple and small closure errors become large angle errors
# (MODEL.md section 4): the multibody's hinge rate is read as a latch velocity only this far
# [rad] below phi_d.
EARLY_LATCH_RAD = 0.05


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
    """Joint points of the section at fold angle phi [m]: A0, B0, A1, B1, Ht, Hb, Hd (MODEL.md section 1)."""
    a, b, h = geometry.horizontal_half_m, geometry.diagonal_half_m, geometry.height_m
    w = 2.0 * a * math.sin(0.5 * phi_rad)
    hy = -a * math.cos(0.5 * phi_rad)
    dy = -math.sqrt(b * b - (w * w + h * h) / 4.0)
    v = lambda x, y, z: np.array([x, y, z], dtype=np.float64)  # noqa: E731
    return {
        "A0": v(0.0, 0.0, 0.0), "B0": v(0.0, 0.0, h), "A1": v(w, 0.0, 0.0), "B1": v(w, 0.0, h),
        "Ht": v(w / 2, hy, h), "Hb": v(w / 2, hy, 0.0), "Hd": v(w / 2, dy, h / 2),
    }


def psi_rad(geometry: SectionGeometry, phi_rad: float) -> float:
    """Interior angle of the diagonal V at fold angle phi: psi = 2 asin(d / 2b)."""
    w = 2.0 * geometry.horizontal_half_m * math.sin(0.5 * phi_rad)
    d = math.hypot(w, geometry.height_m)
    return 2.0 * math.asin(d / (2.0 * geometry.diagonal_half_m))


def add_section(builder, geometry: SectionGeometry, phi0_rad: float, friction_nms: float) -> dict[str, int]:
    """Add one section at the phi0 pose to `builder`; returns the indices of its middle hinges.

    Keys "top", "bottom", "diagonal": joint index of each V's middle hinge, whose coordinate is
    phi - phi0 (top, bottom) or psi - psi0 (diagonal).
    """
    g = geometry
    P = section_points(g, phi0_rad)
    m_h, m_d, m_v = g.horizontal_half_mass_kg, g.diagonal_half_mass_kg, g.vertical_mass_kg
    # Upper limits of the middle hinges: the latch, in each hinge's own coordinate.
    q_latch_phi = g.phi_latch_rad - phi0_rad
    q_latch_psi = psi_rad(g, g.phi_latch_rad) - psi_rad(g, phi0_rad)
    inf = math.inf
    z_axis = np.array([0.0, 0.0, 1.0])
    y_axis = np.array([0.0, 1.0, 0.0])

    def rod(p, q, mass, label):
        c = 0.5 * (P[p] + P[q])
        body = builder.add_link(xform=_tf(c), mass=mass, inertia=_rod_inertia(mass, P[p], P[q]), label=label)
        return body, c

    def rel(point, centre):
        return _tf(P[point] - centre)

    # Hinges with no latch and no load are free: infinite limits use no limit rows.
    free = dict(limit_lower=-inf, limit_upper=inf)
    hinge = dict(limit_lower=-inf, damping=friction_nms)

    # Right vertical, guided along x; its centre starts at (w0, 0, h/2).
    vr, vr_c = rod("A1", "B1", m_v, "vertical_right")
    tree = [builder.add_joint_prismatic(-1, vr, parent_xform=_tf(vr_c), child_xform=_tf((0, 0, 0)),
                                        axis=wp.vec3(1.0, 0.0, 0.0), **free)]
    middle = {}
    closures = []
    for name, p0, hinge_pt, p1 in (("top", "B0", "Ht", "B1"), ("bottom", "A0", "Hb", "A1")):
        left, lc = rod(p0, hinge_pt, m_h, f"{name}_left")
        right, rc = rod(hinge_pt, p1, m_h, f"{name}_right")
        tree.append(builder.add_joint_revolute(-1, left, parent_xform=_tf(P[p0]), child_xform=rel(p0, lc),
                                               axis=wp.vec3(*z_axis), **free))
        # The interior angle grows as the relative rotation about +z shrinks: axis -z gives q = phi - phi0.
        middle[name] = builder.add_joint_revolute(left, right, parent_xform=rel(hinge_pt, lc),
                                                  child_xform=rel(hinge_pt, rc), axis=wp.vec3(*-z_axis),
                                                  limit_upper=q_latch_phi, **hinge)
        tree.append(middle[name])
        closures.append((right, rc, p1))

    # Diagonal V: its plane is spanned by the chord A0-B1 and y; the fold axis is its normal.
    chord = P["B1"] - P["A0"]
    fold = np.cross(y_axis, chord / np.linalg.norm(chord))
    fold /= np.linalg.norm(fold)
    lower, loc = rod("A0", "Hd", m_d, "diagonal_lower")
    upper, upc = rod("Hd", "B1", m_d, "diagonal_upper")
    # Universal joint: first axis y fixed in the vertical, second the fold axis carried by it.
    dof = newton.ModelBuilder.JointDofConfig
    tree.append(builder.add_joint_d6(-1, lower, parent_xform=_tf(P["A0"]), child_xform=rel("A0", loc),
                                     angular_axes=[dof(axis=wp.vec3(*y_axis), **free),
                                                   dof(axis=wp.vec3(*fold), **free)]))
    # The relative rotation of the halves about chord x y is pi - psi: the axis y x chord gives q = psi - psi0.
    middle["diagonal"] = builder.add_joint_revolute(lower, upper, parent_xform=rel("Hd", loc),
                                                    child_xform=rel("Hd", upc), axis=wp.vec3(*fold),
                                                    limit_upper=q_latch_psi, **hinge)
    tree.append(middle["diagonal"])
    builder.add_articulation(tree, label="section")

    # Loop closures at the right vertical (outside the articulation).
    for body, centre, point in closures:
        kw = dict(parent_xform=_tf(P[point] - vr_c), child_xform=rel(point, centre))
        builder.add_joint_revolute(vr, body, axis=wp.vec3(*z_axis), **kw)
    builder.add_joint_ball(vr, upper, parent_xform=_tf(P["B1"] - vr_c), child_xform=rel("B1", upc))
    return middle


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by Warp quaternions q (..., 4), stored (x, y, z, w)."""
    u, w = q[..., :3], q[..., 3:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def loop_closure_gap_m(model, state) -> np.ndarray:
    """Distance between the parent and child anchors of every loop-closing joint [m], shape (worlds, loops)."""
    loop = np.nonzero(model.joint_articulation.numpy() < 0)[0]
    body_q = state.body_q.numpy().astype(np.float64)
    ends = []
    for bodies, frames in ((model.joint_parent, model.joint_X_p), (model.joint_child, model.joint_X_c)):
        bq = body_q[bodies.numpy()[loop]]
        x = frames.numpy().astype(np.float64)[loop]
        ends.append(bq[:, :3] + _quat_rotate(bq[:, 3:], x[:, :3]))
    return np.linalg.norm(ends[0] - ends[1], axis=-1).reshape(model.world_count, -1)


def simulate_section_newton(geometry: SectionGeometry, torque_nm_per_step, friction_nms=0.0,
                            phi0_rad=None, dt_s: float = 5.0e-4, stop_when_latched: bool = True,
                            device: str = "cpu", **solver_kwargs) -> dict:
    """Simulate sections from rest under piecewise-constant torque schedules, one Newton world each.

    Args:
        geometry: the section.
        torque_nm_per_step: torque at each of the three V middle hinges [N m], one value per
            control period (geometry.control_dt_s), shape (steps,) or (worlds, steps); negative
            values act as zero (the cable only pulls).
        friction_nms: viscous friction c at each V hinge [N m s], scalar or one per world.
        phi0_rad: initial fold angle [rad] (default: the geometry's phi0), scalar or one per world.
        dt_s: Newton time step [s]; it must divide the control period.
        stop_when_latched: stop once every world has latched (later samples read phi_d, 0).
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
    num_worlds, num_steps = torque.shape
    friction = np.broadcast_to(np.asarray(friction_nms, dtype=np.float64), (num_worlds,))
    phi0 = np.broadcast_to(np.asarray(g.phi0_rad if phi0_rad is None else phi0_rad, dtype=np.float64),
                           (num_worlds,))
    if not (np.all(friction >= 0.0) and np.all((phi0 > 0.0) & (phi0 < g.phi_latch_rad))):
        raise ValueError("friction_nms must be >= 0 and phi0_rad inside (0, phi_d)")
    substeps = int(round(g.control_dt_s / dt_s))
    if substeps < 1 or abs(substeps * dt_s - g.control_dt_s) > 1e-9 * g.control_dt_s:
        raise ValueError(f"dt_s = {dt_s} must divide the control period {g.control_dt_s} s")

    builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    hinges = []
    for i in range(num_worlds):
        joint_offset = builder.joint_count
        world = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        local = add_section(world, g, float(phi0[i]), float(friction[i]))
        builder.add_world(world)
        hinges.append([joint_offset + local[k] for k in ("top", "bottom", "diagonal")])
    model = builder.finalize(device=device)
    hinges = np.asarray(hinges)
    q_start, qd_start = model.joint_q_start.numpy(), model.joint_qd_start.numpy()
    top_q, top_qd, hinge_dofs = q_start[hinges[:, 0]], qd_start[hinges[:, 0]], qd_start[hinges]
    # The latch is the top or bottom V reaching its limit. The diagonal's own limit engages a few
    # ms early: near straight psi is 78 rad per metre of width, and Steel's 12 PGS iterations leave
    # the loops ~1e-5 m of give under the latch impulse (48 iterations halve the lead).
    phi_q = q_start[hinges[:, :2]]
    phi_upper = model.joint_limit_upper.numpy()[hinge_dofs[:, :2]]

    solver = newton.solvers.SolverSteel(model, **{**solver_kwargs, "enable_joint_limits": True})
    s0, s1 = model.state(), model.state()
    control = model.control()
    joint_f = np.zeros(model.joint_dof_count, dtype=np.float32)

    phi_d = g.phi_latch_rad
    phi = np.full((num_worlds, num_steps + 1), phi_d)
    phidot = np.zeros((num_worlds, num_steps + 1))
    phi[:, 0] = phi0
    t_latch = np.full(num_worlds, -1.0)
    phi_early, phidot_early = phi0.copy(), np.zeros(num_worlds)
    gap = np.zeros(num_worlds)
    q, qd = phi0.copy(), np.zeros(num_worlds)
    for k in range(num_steps):
        joint_f[hinge_dofs] = np.maximum(torque[:, k], 0.0)[:, None]
        control.joint_f.assign(joint_f)
        for s in range(substeps):
            solver.step(s0, s1, control, None, dt_s)
            s0, s1 = s1, s0
            q_prev, qd_prev = q, qd
            q = s0.joint_q.numpy()[top_q] + phi0
            qd = s0.joint_qd.numpy()[top_qd]
            early = (t_latch < 0.0) & (q <= phi_d - EARLY_LATCH_RAD)
            phi_early[early], phidot_early[early] = q[early], qd[early]
            at_limit = (s0.joint_q.numpy()[phi_q] >= phi_upper - LATCH_TOL_RAD).any(axis=1)
            newly = (t_latch < 0.0) & at_limit
            if newly.any():
                # The limit row stops the hinge inside this step: place the crossing on the
                # free motion from the previous state.
                frac = np.clip((phi_d - q_prev) / np.maximum(qd_prev * dt_s, 1e-30), 0.0, 1.0)
                t_latch[newly] = ((k * substeps + s + frac) * dt_s)[newly]
        phi[:, k + 1], phidot[:, k + 1] = q, qd
        gap = np.maximum(gap, loop_closure_gap_m(model, s0).max(axis=1))
        if stop_when_latched and (t_latch >= 0.0).all():
            break
    return dict(t_s=g.control_dt_s * np.arange(num_steps + 1), phi_rad=phi, phidot_rad_s=phidot,
                t_latch_s=t_latch, phi_early_rad=phi_early, phidot_early_rad_s=phidot_early,
                closure_gap_m=gap)
