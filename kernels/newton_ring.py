"""Independent multibody reference of a small closed ring of sections in Newton (docs/model.md section 4.2).

Section k spans verticals k and k+1 (mod N) and is built from the same six V rods and joints as
the single-section reference (`kernels.newton_section.add_section_rods`), placed in its own frame:
x along the ring tangent e_k = (cos 2 pi k/N, sin 2 pi k/N), y radial toward the ring axis, z up;
the V hinges fold outward (-y) and the diagonal runs from vertical k at z = 0 to vertical k+1 at
z = h.

The verticals are rigid bodies that never rotate. Vertical 0 floats in the ring plane (a D6 joint
with linear axes x, y) or, `clamped`, is the world; vertical k+1 slides on a prismatic joint along
e_k from vertical k. These guides are the synchronizing joints: they keep every section's chord
along e_k, so the two sections at each vertical stay symmetric about its radial plane and the
polygon stays equiangular (exterior angle 2 pi / N), exactly the constraint set of the reduced
ring (vertex k at p_0 + sum_{j<k} w_j e_j). The ring is cut at vertical 0: the chain of guides
ends in a second body for vertical 0 (half its mass each), tied to the first by a loop-closing ball
joint, which closes the ring (sum_k w_k e_k = 0) and leaves N - 2 shape degrees of freedom.

Each section's V loops close at its right vertical as in the single section (z-revolutes and a
ball), so the ring's tree of 8N + 1 joints carries 3N + 1 loop closures, all solved by
`SolverSteel`. The middle hinges are tree joints with the damping, the torque, the latch (upper
limit) and optionally the fold stop (lower limit).
"""

from __future__ import annotations

import math

import newton
import numpy as np
import warp as wp

from kernels.geometry import SectionGeometry
from kernels.newton_section import _rod_inertia, _tf, add_section_rods, loop_closure_gap_m, run_schedule

# Steel's PGS iterations per step for the ring. Each section's V loops close through the long
# chain of guides, and in float32 the sweep's order leaks into the answer: under equal loading
# (N = 6, dt = 5e-4 s) the sections drift apart by 3e-4 rad at 4 iterations, 1.4e-3 at 12
# (Steel's default) and 6e-3 at 200. At 4 the mean angle keeps the first-order lead of
# ~dt/2 * phidot (it halves with dt); with more iterations it falls behind that.
RING_ITERATIONS = 4


def ring_vertices_m(geometry: SectionGeometry, num_sections: int, phi_rad: float) -> np.ndarray:
    """Bottom points (z = 0) of the N verticals of the symmetric ring at fold angle phi, centred on the axis [m]."""
    n = num_sections
    e = np.stack([np.cos(2 * np.pi * np.arange(n) / n), np.sin(2 * np.pi * np.arange(n) / n), np.zeros(n)], axis=1)
    p = np.concatenate([np.zeros((1, 3)), np.cumsum(float(geometry.width_m(phi_rad)) * e, axis=0)[:-1]])
    return p - p.mean(axis=0)


def build_ring(
    geometry: SectionGeometry,
    num_sections: int,
    phi0_rad: float,
    friction_nms=0.0,
    phi_min_rad: float | None = None,
    clamped: bool = False,
    device: str = "cpu",
):
    """Newton model of the ring at the symmetric phi0 pose, one world.

    `friction_nms` [N m s] is a scalar, one value per section (sections,), or one per hinge
    (sections, 3) in the cable's order top, diagonal, bottom. Returns (model, middle, verticals):
    middle (sections, 3) the (top, diagonal, bottom) middle-hinge joints of each section;
    verticals (sections,) the body of each vertical (for vertical 0 the end of the chain of
    guides, which moves with it).
    """
    g, n = geometry, int(num_sections)
    if n < 3:
        raise ValueError(f"a ring needs at least 3 sections, got {n}")
    friction = np.asarray(friction_nms, dtype=np.float64)
    friction = np.broadcast_to(friction[:, None] if friction.ndim == 1 else friction, (n, 3))
    if not np.all(np.isfinite(friction) & (friction >= 0.0)):
        raise ValueError("friction_nms must be finite and >= 0")
    builder = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    base = ring_vertices_m(g, n, phi0_rad)
    half_h = np.array([0.0, 0.0, 0.5 * g.height_m])
    e = [np.array([math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n), 0.0]) for k in range(n)]
    free = dict(limit_lower=-math.inf, limit_upper=math.inf)

    def vertical(k, mass, label):
        c = base[k] + half_h
        body = builder.add_link(
            xform=_tf(c), mass=mass, label=label, inertia=_rod_inertia(mass, c - half_h, c + half_h)
        )
        return body, c

    tree = []
    # Vertical 0 is cut in two bodies of half its mass each, joined again by the ball closure below.
    if clamped:
        v0, v0_c = -1, np.zeros(3)
    else:
        v0, v0_c = vertical(0, 0.5 * g.vertical_mass_kg, "vertical_0")
        dof = newton.ModelBuilder.JointDofConfig
        tree.append(
            builder.add_joint_d6(
                -1,
                v0,
                parent_xform=_tf(v0_c),
                child_xform=_tf((0, 0, 0)),
                linear_axes=[dof(axis=wp.vec3(1.0, 0.0, 0.0), **free), dof(axis=wp.vec3(0.0, 1.0, 0.0), **free)],
            )
        )
    verticals = [(v0, v0_c)]
    for k in range(1, n + 1):
        end = k == n
        body, c = vertical(
            k % n, (0.5 if end else 1.0) * g.vertical_mass_kg, "vertical_0_end" if end else f"vertical_{k}"
        )
        parent, parent_c = verticals[-1]
        # The guide along e_{k-1}: section k-1's chord keeps its direction; its width is the travel.
        tree.append(
            builder.add_joint_prismatic(
                parent,
                body,
                parent_xform=_tf(c - parent_c),
                child_xform=_tf((0, 0, 0)),
                axis=wp.vec3(*e[k - 1]),
                **free,
            )
        )
        verticals.append((body, c))

    rods = []
    for k in range(n):
        rotation = np.array([[e[k][0], -e[k][1], 0.0], [e[k][1], e[k][0], 0.0], [0.0, 0.0, 1.0]])
        rods.append(
            add_section_rods(
                builder,
                g,
                phi0_rad,
                friction[k],
                left=verticals[k],
                right=verticals[k + 1],
                rotation=rotation,
                origin_m=base[k],
                phi_min_rad=phi_min_rad,
            )
        )
        tree.extend(rods[-1]["tree"])
    builder.add_articulation(tree, label="ring")
    for r in rods:
        r["closures"]()
    end, end_c = verticals[-1]
    builder.add_joint_ball(v0, end, parent_xform=_tf(end_c - v0_c), child_xform=_tf((0, 0, 0)))
    scene = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
    scene.add_world(builder)
    model = scene.finalize(device=device)
    middle = np.array([[r["middle"][h] for h in ("top", "diagonal", "bottom")] for r in rods])
    bodies = np.array([verticals[n][0]] + [b for b, _ in verticals[1:n]])
    return model, middle, bodies


def simulate_ring_newton(
    geometry: SectionGeometry,
    num_sections: int,
    torque_nm_per_step,
    friction_nms=0.0,
    phi0_rad: float | None = None,
    dt_s: float = 5.0e-4,
    phi_min_rad: float | None = None,
    clamped: bool = False,
    stop_when: str = "all",
    device: str = "cpu",
    **solver_kwargs,
) -> dict:
    """Simulate the ring from rest at the symmetric phi0 pose under piecewise-constant hinge torques.

    Args:
        geometry: the section.
        num_sections: N, at least 3.
        torque_nm_per_step: torque at each of a section's three V middle hinges [N m], one value per
            control period (geometry.control_dt_s), shape (steps,) for every section,
            (sections, steps) or one per hinge (sections, 3, steps) in cable order top, diagonal,
            bottom (cable_torques_nm: what the reduced ring's cables give); negative values act
            as zero. Equal torques everywhere are the symmetric loading of a cable with no
            capstan loss.
        friction_nms: viscous friction c [N m s]: scalar, per section (sections,) or per hinge
            (sections, 3), top, diagonal, bottom.
        phi0_rad: initial fold angle of every section (default: the geometry's phi0).
        dt_s: Newton time step [s]; it must divide the control period.
        phi_min_rad: fold stop (lower limit of the middle hinges), None for none.
        clamped: vertical 0 fixed to the world instead of floating.
        stop_when: "all" stops once every section has latched, "first" once one has, "never" runs
            the whole schedule; later samples read phi_d, 0.
        solver_kwargs: passed on to `SolverSteel` (default iterations RING_ITERATIONS; joint
            limits always on).

    Returns:
        dict of numpy arrays: t_s (steps + 1,); phi_rad, phidot_rad_s (sections, steps + 1) read
        from each section's top V middle hinge; t_latch_s (sections,; -1 if none);
        phi_early_rad, phidot_early_rad_s (sections,), the last reading with
        phi_d - phi >= EARLY_LATCH_RAD; closure_gap_m, the largest anchor gap of all loop
        closures at the control instants; centroid_drift_m, the largest distance the centroid of
        the verticals moved (zero by symmetry under equal loading).
    """
    g, n = geometry, int(num_sections)
    phi0 = g.phi0_rad if phi0_rad is None else float(phi0_rad)
    if not (0.0 < phi0 < g.phi_latch_rad) or (phi_min_rad is not None and phi0 < phi_min_rad):
        raise ValueError(f"phi0_rad = {phi0} must lie in [phi_min, phi_d)")
    torque = np.asarray(torque_nm_per_step, dtype=np.float64)
    torque = torque if torque.ndim == 3 else np.broadcast_to(torque, (n, torque.shape[-1]))
    if torque.shape[:-1] not in ((n,), (n, 3)):
        raise ValueError(f"torque_nm_per_step of shape {torque.shape} does not fit {n} sections")
    model, middle, vertical_bodies = build_ring(
        g, n, phi0, friction_nms, phi_min_rad=phi_min_rad, clamped=clamped, device=device
    )
    track = dict(gap=0.0, drift=0.0, centroid=None)

    def observe(state):
        track["gap"] = max(track["gap"], float(loop_closure_gap_m(model, state).max()))
        centroid = state.body_q.numpy()[vertical_bodies, :3].astype(np.float64).mean(axis=0)
        if track["centroid"] is None:
            track["centroid"] = centroid
        track["drift"] = max(track["drift"], float(np.linalg.norm(centroid - track["centroid"])))

    # Rows: 13 per section's loops, 3 for the ring's cut, up to 6 limits per section near them.
    kw = {"iterations": RING_ITERATIONS, "articulation_constraint_max": 19 * n + 3, **solver_kwargs}
    out = run_schedule(
        model, middle, np.full(n, phi0), g.phi_latch_rad, torque, g.control_dt_s, dt_s, stop_when, observe, **kw
    )
    return {**out, "closure_gap_m": track["gap"], "centroid_drift_m": track["drift"]}


def cable_torques_nm(params, tension_n_per_step) -> np.ndarray:
    """The hinge torques the reduced ring's cables give (kernels.ring: motor m drives sections
    m N/M .. (m + 1) N/M - 1; the torque at a pulley is r_i times the tension arriving there,
    r_i exp(-mu_p beta i) T_m), from motor tensions (steps, motors) [N]: shape (sections, 3,
    steps), top, diagonal, bottom, as simulate_ring_newton takes them."""
    from kernels.ring import cable_arms_m, cable_layout

    tension = np.asarray(tension_n_per_step, dtype=np.float64)
    motor, _ = cable_layout(params)
    return cable_arms_m(params)[:, :, None] * tension[:, motor].T[:, None, :]
