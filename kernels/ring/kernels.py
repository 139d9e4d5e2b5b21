"""The ring's Warp kernels, built per (scalar type, N) (docs/model.md sections 2.11-2.18).

- `step`: one control period (docs/model.md section 2.11), one thread per ring: per substep,
  pieces of RK4, each ending with its events placed and applied (sections 2.12-2.16);
- `step_lanes`: the same with a block per ring and a lane per section (section 2.21, lanes.py),
  its pieces with events done by `finish_piece`, step's own sequence;
- `reset`: masked rings back at rest, closed (section 2.18);
- `diagnostics`: energies, momentum, closure gap, accelerations and powers at the current state.
"""

import functools
import math
from typing import NamedTuple

import warp as wp

from kernels.ring.events import make_event_funcs
from kernels.ring.funcs import make_funcs
from kernels.ring.lanes import block_barrier, make_lane_funcs
from kernels.ring.params import KERNEL_OPTIONS, MODE_FREE, MODE_LATCHED, PROJECTION_PASSES_SMOOTH

DIAGNOSTIC_NAMES = (
    "kinetic_energy_j",
    "momentum_x_kg_m_s",
    "momentum_y_kg_m_s",
    "closure_x_m",
    "closure_y_m",
    "base_acc_x_m_s2",
    "base_acc_y_m_s2",
    "closure_force_x_n",
    "closure_force_y_n",
    "hinge_power_w",
    "friction_power_w",
    "motor_power_w",
)


class RingKernels(NamedTuple):
    """The kernels of an N-section ring in one scalar type (see ring_step, ring_reset,
    ring_diagnostics for their launches)."""

    step: object
    step_lanes: object
    reset: object
    diagnostics: object
    apply_tension: object


@functools.cache
def make_kernels(dtype, n: int, lanes_max_registers: int | None = None) -> RingKernels:
    """The step, reset and diagnostics kernels of an N-section ring for one scalar type (cached);
    lanes_max_registers caps step_lanes' registers per thread on CUDA (None: the compiler's choice)."""
    f = make_funcs(dtype, n)
    ev = make_event_funcs(dtype, n)
    vec, ivec, vec2, vec3, Params, Loads = f.vec, f.ivec, f.vec2, f.vec3, f.Params, f.Loads
    zero, half = f.zero, f.half
    loads_of, locks_of, solve, momenta, project = f.loads_of, f.locks_of, f.solve, f.momenta, f.project
    piece_length, rk4, closure_gap = f.piece_length, f.rk4, f.closure_gap
    release_stopped, event_kind, crossing_times = ev.release_stopped, ev.event_kind, ev.crossing_times
    net_work, place_events, events_at_end = ev.net_work, ev.place_events, ev.events_at_end
    record_latches, latch_group_of, plastic_impact = ev.record_latches, ev.latch_group, ev.plastic_impact

    @wp.func
    def events_ahead(xn: vec, mode: ivec, p: Params) -> int:
        """How many free hinges end the piece past the latch zone's edge or below the stop."""
        count = int(0)
        for k in range(n):
            if event_kind(mode[k], xn[k], p) != MODE_FREE:
                count = count + 1
        return count

    @wp.func
    def finish_piece(
        i: int,
        x: vec,
        v: vec,
        pb: vec2,
        vb: vec2,
        mode: ivec,
        lock: ivec,
        h_piece: dtype,
        xn: vec,
        vn: vec,
        pbn: vec2,
        vbn: vec2,
        wk: vec3,
        k1a: vec,
        work: vec3,
        impact: dtype,
        t_sub: dtype,
        t_step_end: dtype,
        x_start: vec,
        v_start: vec,
        vb_start: vec2,
        ld: Loads,
        p: Params,
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
    ):
        """A piece from (x, v, pb, vb) at t_sub whose RK4 step (xn, vn, pbn, vbn, works wk,
        accelerations k1a at its start) ends with events: segment 0 is redone up to the first
        event, the events applied, and segment 1 finishes the piece (its own events placed by
        interpolation only). Returns the state, the modes and the works after the piece.

        step_kernel's segment loop, for step_lanes. step_kernel keeps its loop inline: calling
        this instead gave the same results but, for sm_90, a 7.4 KB stack frame against 6.4 KB."""
        rem = h_piece
        t_in = zero
        for seg in range(2):
            if seg == 1:
                # integrate the finishing segment
                xn, vn, pbn, vbn, wk, k1a = rk4(x, v, pb, vb, lock, rem, ld, p)
                if events_ahead(xn, mode, p) == 0:
                    x, v = project(xn, vn, lock, lock, PROJECTION_PASSES_SMOOTH, p)
                    pb = pbn
                    vb = vbn
                    work = work + wk
                    break
            # find the events: when each hinge crosses, from both ends of the segment
            taus, vels, first_tau = crossing_times(x, v, k1a, xn, vn, mode, rem, lock, ld, p)
            hit = ivec()  # the mode each hinge meets now (MODE_FREE: none)
            ke_event = zero  # the ring's kinetic energy there, for latch records
            accs = vec()  # a hit's acceleration at the event, where known
            if seg == 0:
                # place them: redo the segment up to the first crossing; those within the event
                # window of it happen there
                xs, vs, pbs, vbs, wks, k1s = rk4(x, v, pb, vb, lock, first_tau, ld, p)
                net = net_work(work, wks, impact)
                hit, taus, vels, accs, ke_event = place_events(
                    xs, vs, vbs, net, xn, mode, taus, vels, first_tau, x_start, v_start, vb_start, lock, ld, p
                )
                x = xs
                v = vs
                pb = pbs
                vb = vbs
                work = work + wks
            else:
                # the finishing segment: its events happen where it ends
                net = net_work(work, wk, impact)
                hit, vels, ke_event = events_at_end(xn, vn, vbn, net, mode, vels, x_start, v_start, vb_start, p)
                x = xn
                v = vn
                pb = pbn
                vb = vbn
                work = work + wk
            # apply them: latch records (bounded by the ring's energy) and stops ...
            old = mode
            t_seg = t_sub + t_in
            mode, first_k, first_tau_k, first_vel = record_latches(
                i,
                hit,
                taus,
                vels,
                accs,
                ke_event,
                mode,
                t_seg,
                t_step_end,
                t_latch_s,
                phidot_latch_rad_s,
                latch_group,
                p,
            )
            if first_k >= 0:
                # ... the sections the closure then holds straight latch with the first ...
                mode = latch_group_of(
                    i, old, mode, first_k, t_seg + first_tau_k, first_vel, t_latch_s, phidot_latch_rad_s, latch_group
                )
            # ... and the plastic impact, its kinetic energy booked as impact loss
            x, v, vb, lock, ke_before, ke_after = plastic_impact(x, v, vb, old, mode, lock, ld, p)
            impact = impact + ke_before - ke_after
            t_in = t_in + first_tau
            rem = rem - first_tau
        return x, v, pb, vb, mode, work, impact

    @wp.func
    def ring_params(p_rings: Params, rod_masses: wp.array2d(dtype=dtype), i: int):
        """The constants of ring i: the shared ones with the ring's own rod masses (RingModel.rod_masses)."""
        p = p_rings
        p.m_h = rod_masses[i, 0]
        p.m_d = rod_masses[i, 1]
        p.m_body = rod_masses[i, 2]
        p.floor_w = rod_masses[i, 3]
        return p

    @wp.kernel(module="unique", module_options=KERNEL_OPTIONS)
    def step_kernel(
        p_rings: Params,
        rod_masses: wp.array2d(dtype=dtype),
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        motor_tension_n: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
        tension_n: wp.array2d(dtype=dtype),
        base_pos_m: wp.array(dtype=vec2),
        base_vel_m_s: wp.array(dtype=vec2),
        motor_work_j: wp.array(dtype=dtype),
        hinge_work_j: wp.array(dtype=dtype),
        friction_loss_j: wp.array(dtype=dtype),
        impact_loss_j: wp.array(dtype=dtype),
        step_count: wp.array(dtype=wp.int32),
    ):
        i = wp.tid()
        p = ring_params(p_rings, rod_masses, i)
        steps_done = step_count[i]
        step_count[i] = steps_done + 1
        # the loads of this step: the motor tensions are held over the control period
        ld = loads_of(i, motor_tension_n, friction_nms, cable_terms, p)
        x = vec()
        v = vec()
        mode = ivec()
        n_latched = int(0)
        for k in range(n):
            x[k] = phi_rad[i, k]
            v[k] = phidot_rad_s[i, k]
            mode[k] = hinge_mode[i, k]
            tension_n[i, k] = ld.tension[k] * cable_terms[i, k, 2]  # arriving at the top pulley
            if mode[k] == MODE_LATCHED:
                n_latched = n_latched + 1
        if n_latched == n:
            return  # a deployed ring does not move
        pb = base_pos_m[i]
        vb = base_vel_m_s[i]
        work = vec3(zero, zero, zero)
        impact = zero
        t0 = dtype(steps_done) * p.control_dt
        t_step_end = t0 + p.control_dt
        # the step's start, for the energy bound of latch records
        x_start = x
        v_start = v
        vb_start = vb
        for sub in range(p.substeps):
            done = zero
            pieces = int(0)
            last = int(0)
            while last == 0:
                # a piece: the substep, or a shorter one while a hinge turns fast
                h_piece, last = piece_length(x, v, mode, done, pieces, p)
                pieces = pieces + 1
                t_sub = t0 + dtype(sub) * p.dt_sub + done
                # a stopped hinge that the loads would open is let go at the piece's start
                mode = release_stopped(x, v, mode, ld, p)
                lock = locks_of(mode)
                # Segment 0 spans the piece; at an event it is redone up to the first event and
                # segment 1 finishes the piece (its own events are placed by interpolation only).
                rem = h_piece
                t_in = zero
                for seg in range(2):
                    # integrate the segment
                    xn, vn, pbn, vbn, wk, k1a = rk4(x, v, pb, vb, lock, rem, ld, p)
                    if events_ahead(xn, mode, p) == 0:
                        # no event: back onto the closure (RK4 drifts off it), and on
                        x, v = project(xn, vn, lock, lock, PROJECTION_PASSES_SMOOTH, p)
                        pb = pbn
                        vb = vbn
                        work = work + wk
                        break
                    # find the events: when each hinge crosses, from both ends of the segment
                    taus, vels, first_tau = crossing_times(x, v, k1a, xn, vn, mode, rem, lock, ld, p)
                    hit = ivec()  # the mode each hinge meets now (MODE_FREE: none)
                    ke_event = zero  # the ring's kinetic energy there, for latch records
                    accs = vec()  # a hit's acceleration at the event, where known
                    if seg == 0:
                        # place them: redo the segment up to the first crossing; those within
                        # the event window of it happen there
                        xs, vs, pbs, vbs, wks, k1s = rk4(x, v, pb, vb, lock, first_tau, ld, p)
                        net = net_work(work, wks, impact)
                        hit, taus, vels, accs, ke_event = place_events(
                            xs, vs, vbs, net, xn, mode, taus, vels, first_tau, x_start, v_start, vb_start, lock, ld, p
                        )
                        x = xs
                        v = vs
                        pb = pbs
                        vb = vbs
                        work = work + wks
                    else:
                        # the finishing segment: its events happen where it ends
                        net = net_work(work, wk, impact)
                        hit, vels, ke_event = events_at_end(xn, vn, vbn, net, mode, vels, x_start, v_start, vb_start, p)
                        x = xn
                        v = vn
                        pb = pbn
                        vb = vbn
                        work = work + wk
                    # apply them: latch records (bounded by the ring's energy) and stops ...
                    old = mode
                    t_seg = t_sub + t_in
                    mode, first_k, first_tau_k, first_vel = record_latches(
                        i,
                        hit,
                        taus,
                        vels,
                        accs,
                        ke_event,
                        mode,
                        t_seg,
                        t_step_end,
                        t_latch_s,
                        phidot_latch_rad_s,
                        latch_group,
                        p,
                    )
                    if first_k >= 0:
                        # ... the sections the closure then holds straight latch with the first ...
                        mode = latch_group_of(
                            i,
                            old,
                            mode,
                            first_k,
                            t_seg + first_tau_k,
                            first_vel,
                            t_latch_s,
                            phidot_latch_rad_s,
                            latch_group,
                        )
                    # ... and the plastic impact, its kinetic energy booked as impact loss
                    x, v, vb, lock, ke_before, ke_after = plastic_impact(x, v, vb, old, mode, lock, ld, p)
                    impact = impact + ke_before - ke_after
                    t_in = t_in + first_tau
                    rem = rem - first_tau
                done = done + h_piece
        for k in range(n):
            phi_rad[i, k] = x[k]
            phidot_rad_s[i, k] = v[k]
            hinge_mode[i, k] = mode[k]
        base_pos_m[i] = pb
        base_vel_m_s[i] = vb
        hinge_work_j[i] = hinge_work_j[i] + work[0]
        friction_loss_j[i] = friction_loss_j[i] + work[1]
        motor_work_j[i] = motor_work_j[i] + work[2]
        impact_loss_j[i] = impact_loss_j[i] + impact

    lanes = make_lane_funcs(dtype, n)
    Packet, block_dim, share, gather, count_lanes = (
        lanes.Packet,
        lanes.block_dim,
        lanes.share,
        lanes.gather,
        lanes.count_lanes,
    )
    loads_of_lane, piece_length_lane, release_stopped_lane = (
        lanes.loads_of_lane,
        lanes.piece_length_lane,
        lanes.release_stopped_lane,
    )
    rk4_lane, events_ahead_lane, project_lane = lanes.rk4_lane, lanes.events_ahead_lane, lanes.project_lane

    @wp.kernel(module="unique", module_options=KERNEL_OPTIONS, cuda_max_registers=lanes_max_registers)
    def step_lanes_kernel(
        p_rings: Params,
        rod_masses: wp.array2d(dtype=dtype),
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        motor_tension_n: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
        tension_n: wp.array2d(dtype=dtype),
        base_pos_m: wp.array(dtype=vec2),
        base_vel_m_s: wp.array(dtype=vec2),
        motor_work_j: wp.array(dtype=dtype),
        hinge_work_j: wp.array(dtype=dtype),
        friction_loss_j: wp.array(dtype=dtype),
        impact_loss_j: wp.array(dtype=dtype),
        step_count: wp.array(dtype=wp.int32),
    ):
        """step_kernel with a block per ring and a lane per section (lanes.py): the smooth pieces
        lane by lane; a piece with events on the whole ring, as step_kernel has it, by lane 0."""
        i, k = wp.tid()
        p = ring_params(p_rings, rod_masses, i)
        s = wp.tile_zeros(shape=block_dim, dtype=Packet, storage="shared")
        steps_done = step_count[i]
        ld = loads_of_lane(i, k, motor_tension_n, friction_nms, cable_terms, p)
        x = zero
        v = zero
        mode = int(MODE_LATCHED)  # lanes past N: held, outside every sum
        if k < n:
            x = phi_rad[i, k]
            v = phidot_rad_s[i, k]
            mode = hinge_mode[i, k]
            tension_n[i, k] = ld.tension * cable_terms[i, k, 2]  # arriving at the top pulley
        latched = int(0)
        if k < n and mode == MODE_LATCHED:
            latched = 1
        n_latched = count_lanes(latched)  # every lane has read step_count
        if k == 0:
            step_count[i] = steps_done + 1
        if n_latched == n:
            return  # a deployed ring does not move
        pb = base_pos_m[i]
        vb = base_vel_m_s[i]
        work = vec3(zero, zero, zero)
        impact = zero
        t0 = dtype(steps_done) * p.control_dt
        t_step_end = t0 + p.control_dt
        x_start = x
        v_start = v
        vb_start = vb
        for sub in range(p.substeps):
            done = zero
            pieces = int(0)
            last = int(0)
            while last == 0:
                h_piece, last = piece_length_lane(x, v, mode, done, pieces, p, k)
                pieces = pieces + 1
                t_sub = t0 + dtype(sub) * p.dt_sub + done
                mode = release_stopped_lane(x, v, mode, ld, p, k, s)
                lock = int(0)
                if mode != MODE_FREE:
                    lock = 1
                xn, vn, pbn, vbn, wk, k1a = rk4_lane(x, v, pb, vb, lock, h_piece, ld, p, k, s)
                if events_ahead_lane(xn, mode, p, k) == 0:
                    x, v = project_lane(xn, vn, lock, ld, p, k, s)
                    pb = pbn
                    vb = vbn
                    work = work + wk
                else:
                    # the events: lane 0 takes the whole ring and does the piece as step_kernel,
                    # handing the sections and the base back through the state's arrays; the
                    # works stay with lane 0, which books them
                    pk = Packet()
                    pk[0] = x
                    pk[1] = v
                    pk[2] = dtype(mode)
                    pk[3] = xn
                    pk[4] = vn
                    pk[5] = k1a
                    pk[6] = x_start
                    pk[7] = v_start
                    share(s, pk)
                    if k == 0:
                        ring_mode = ivec()
                        for j in range(n):
                            ring_mode[j] = int(wp.tile_extract(s, j)[2])
                        ring_x, ring_v, pb, vb, ring_mode, work, impact = finish_piece(
                            i,
                            gather(s, 0),
                            gather(s, 1),
                            pb,
                            vb,
                            ring_mode,
                            locks_of(ring_mode),
                            h_piece,
                            gather(s, 3),
                            gather(s, 4),
                            pbn,
                            vbn,
                            wk,
                            gather(s, 5),
                            work,
                            impact,
                            t_sub,
                            t_step_end,
                            gather(s, 6),
                            gather(s, 7),
                            vb_start,
                            loads_of(i, motor_tension_n, friction_nms, cable_terms, p),
                            p,
                            t_latch_s,
                            phidot_latch_rad_s,
                            latch_group,
                        )
                        for j in range(n):
                            phi_rad[i, j] = ring_x[j]
                            phidot_rad_s[i, j] = ring_v[j]
                            hinge_mode[i, j] = ring_mode[j]
                        base_pos_m[i] = pb
                        base_vel_m_s[i] = vb
                    block_barrier()
                    if k < n:
                        x = phi_rad[i, k]
                        v = phidot_rad_s[i, k]
                        mode = hinge_mode[i, k]
                    pb = base_pos_m[i]
                    vb = base_vel_m_s[i]
                done = done + h_piece
        if k < n:
            phi_rad[i, k] = x
            phidot_rad_s[i, k] = v
            hinge_mode[i, k] = mode
        if k == 0:
            base_pos_m[i] = pb
            base_vel_m_s[i] = vb
            hinge_work_j[i] = hinge_work_j[i] + work[0]
            friction_loss_j[i] = friction_loss_j[i] + work[1]
            motor_work_j[i] = motor_work_j[i] + work[2]
            impact_loss_j[i] = impact_loss_j[i] + impact

    @wp.kernel(module="unique", module_options=KERNEL_OPTIONS)
    def reset_kernel(
        p_rings: Params,
        rod_masses: wp.array2d(dtype=dtype),
        mask: wp.array(dtype=wp.int32),
        phi0_rad: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
        tension_n: wp.array2d(dtype=dtype),
        base_pos_m: wp.array(dtype=vec2),
        base_vel_m_s: wp.array(dtype=vec2),
        motor_work_j: wp.array(dtype=dtype),
        hinge_work_j: wp.array(dtype=dtype),
        friction_loss_j: wp.array(dtype=dtype),
        impact_loss_j: wp.array(dtype=dtype),
        step_count: wp.array(dtype=wp.int32),
        motor_tension_n: wp.array2d(dtype=dtype),
    ):
        i = wp.tid()
        if mask[i] == 0:
            return
        p = ring_params(p_rings, rod_masses, i)
        per_section = phi0_rad.shape[1] > 1
        x = vec()
        v = vec()
        free = ivec()
        w_sum = zero
        for k in range(n):
            j = int(0)
            if per_section:
                j = k
            x[k] = wp.clamp(phi0_rad[i, j], p.phi_min, p.phi_latch)
            w_sum = w_sum + dtype(2.0) * p.a * wp.sin(half * x[k])
        # unequal initial angles: the nearest closed ring
        x, v = project(x, v, free, free, 8, p)
        for k in range(n):
            phi_rad[i, k] = x[k]
            phidot_rad_s[i, k] = zero
            hinge_mode[i, k] = MODE_FREE
            t_latch_s[i, k] = dtype(-1.0)
            phidot_latch_rad_s[i, k] = zero
            latch_group[i, k] = -1
            tension_n[i, k] = zero
        # vertical 0 where the regular ring of the mean width, centred on the axis, has it
        w_mean = w_sum / dtype(n)
        tan_half = wp.sin(dtype(math.pi) / dtype(n)) / wp.cos(dtype(math.pi) / dtype(n))
        base_pos_m[i] = vec2(-half * w_mean, -half * w_mean / tan_half)
        base_vel_m_s[i] = vec2(zero, zero)
        motor_work_j[i] = zero
        hinge_work_j[i] = zero
        friction_loss_j[i] = zero
        impact_loss_j[i] = zero
        step_count[i] = 0
        for m in range(motor_tension_n.shape[1]):
            motor_tension_n[i, m] = zero

    vec12 = wp.types.vector(length=len(DIAGNOSTIC_NAMES), dtype=dtype)

    @wp.func
    def vector_of_diagnostics(ke: dtype, mom: vec2, gap: vec2, ab: vec2, lam: vec2, pw: vec3) -> vec12:
        return vec12(ke, mom[0], mom[1], gap[0], gap[1], ab[0], ab[1], lam[0], lam[1], pw[0], pw[1], pw[2])

    @wp.kernel(module="unique", module_options=KERNEL_OPTIONS)
    def diagnostics_kernel(
        p_rings: Params,
        rod_masses: wp.array2d(dtype=dtype),
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        motor_tension_n: wp.array2d(dtype=dtype),
        phi_rad: wp.array2d(dtype=dtype),
        phidot_rad_s: wp.array2d(dtype=dtype),
        hinge_mode: wp.array2d(dtype=wp.int32),
        base_vel_m_s: wp.array(dtype=vec2),
        phiddot_out: wp.array2d(dtype=dtype),
        scalars_out: wp.array2d(dtype=dtype),
    ):
        i = wp.tid()
        p = ring_params(p_rings, rod_masses, i)
        ld = loads_of(i, motor_tension_n, friction_nms, cable_terms, p)
        x = vec()
        v = vec()
        mode = ivec()
        for k in range(n):
            x[k] = phi_rad[i, k]
            v[k] = phidot_rad_s[i, k]
            mode[k] = hinge_mode[i, k]
        acc, ab, pw, lam = solve(x, v, locks_of(mode), 0, vec(), ld, vec2(zero, zero), p)
        pm, mom, ke = momenta(x, v, base_vel_m_s[i], p)
        gap = closure_gap(x, p)
        for k in range(n):
            phiddot_out[i, k] = acc[k]
        vals = vector_of_diagnostics(ke, mom, gap, ab, lam, pw)
        for j in range(12):
            scalars_out[i, j] = vals[j]

    @wp.kernel(module="unique", module_options=KERNEL_OPTIONS)
    def apply_tension_kernel(
        command_n: wp.array2d(dtype=dtype),
        tension_max: dtype,
        max_change_n: dtype,
        limited: int,
        applied_n: wp.array2d(dtype=dtype),  # in: the last step's; out: this step's
    ):
        """What each motor applies over the step: its command within [0, T_max], and with a slew
        limit (limited) at most max_change_n from what it applied over the last step."""
        i, m = wp.tid()
        t = wp.clamp(command_n[i, m], zero, tension_max)
        if limited != 0:
            last = applied_n[i, m]
            t = wp.clamp(t, last - max_change_n, last + max_change_n)
        applied_n[i, m] = t

    return RingKernels(step_kernel, step_lanes_kernel, reset_kernel, diagnostics_kernel, apply_tension_kernel)
