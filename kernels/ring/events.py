"""Latches and fold stops of the ring as Warp functions, built per (scalar type, N)
(docs/model.md sections 2.12-2.16).

A piece that ends with a free hinge past the latch zone's edge or below the fold stop has events:
- `event_kind`: which event a free hinge's end of piece means (none, latch, stop);
- `crossing_times`: when each crosses, from the quintic Hermite through the piece's ends
  (`crossing`, `quintic`) (section 2.12);
- `place_events`: the piece redone up to the first crossing, the crossings within the event window
  of it happen there, one Newton step from the redone state (2.12); `events_at_end` marks a
  finishing segment's events where it ends;
- `net_work`, `energy_scale`: a latch's rate is bounded by the ring's energy (2.16);
- `record_latches`: the latch records (`latch_record`: extrapolated on to straight within the
  control step, 2.13, 2.16) and the new modes;
- `latch_group`: the free sections left in a closed half-plane (`half_plane`) latch with the first
  as a group (2.13);
- `plastic_impact`: the momentum-consistent velocity jump, then the locked hinges onto straight or
  the stop, the free angles closing the ring (2.15);
- `release_stopped`: a stopped hinge is let go when, freed, it would open (2.14).
"""

import functools
from typing import NamedTuple

import warp as wp

from kernels.ring.funcs import make_funcs
from kernels.ring.params import MODE_FREE, MODE_LATCHED, MODE_STOPPED, PROJECTION_PASSES_EVENT


class RingEventFuncs(NamedTuple):
    """The event functions of an N-section ring in one scalar type."""

    quintic: object
    crossing: object
    event_kind: object
    crossing_times: object
    net_work: object
    energy_scale: object
    place_events: object
    events_at_end: object
    latch_record: object
    record_latches: object
    half_plane: object
    latch_group: object
    plastic_impact: object
    release_stopped: object


@functools.cache
def make_event_funcs(dtype, n: int) -> RingEventFuncs:
    """The event functions of an N-section ring for one scalar type (cached)."""
    f = make_funcs(dtype, n)
    vec, ivec, vec2, vec3, Params, Loads = f.vec, f.ivec, f.vec2, f.vec3, f.Params, f.Loads
    zero, one, half, tiny = f.zero, f.one, f.half, f.tiny
    section_terms, solve, momenta, project, locks_of = f.section_terms, f.solve, f.momenta, f.project, f.locks_of
    half_n = n // 2

    @wp.func
    def quintic(th: dtype, x0: dtype, hv0: dtype, hha0: dtype, x1: dtype, hv1: dtype, hha1: dtype):
        """Quintic Hermite through both ends' (phi, h phidot, h^2 phiddot): value and d/dtheta."""
        t2 = th * th
        t3 = t2 * th
        t4 = t3 * th
        t5 = t4 * th
        val = (one - dtype(10.0) * t3 + dtype(15.0) * t4 - dtype(6.0) * t5) * x0
        val = val + (th - dtype(6.0) * t3 + dtype(8.0) * t4 - dtype(3.0) * t5) * hv0
        val = val + half * (t2 - dtype(3.0) * t3 + dtype(3.0) * t4 - t5) * hha0
        val = val + half * (t3 - dtype(2.0) * t4 + t5) * hha1
        val = val + (dtype(7.0) * t4 - dtype(4.0) * t3 - dtype(3.0) * t5) * hv1
        val = val + (dtype(10.0) * t3 - dtype(15.0) * t4 + dtype(6.0) * t5) * x1
        der = dtype(30.0) * (t4 - dtype(2.0) * t3 + t2) * (x1 - x0)
        der = der + (one - dtype(18.0) * t2 + dtype(32.0) * t3 - dtype(15.0) * t4) * hv0
        der = der + half * (dtype(2.0) * th - dtype(9.0) * t2 + dtype(12.0) * t3 - dtype(5.0) * t4) * hha0
        der = der + half * (dtype(3.0) * t2 - dtype(8.0) * t3 + dtype(5.0) * t4) * hha1
        der = der + (dtype(28.0) * t3 - dtype(12.0) * t2 - dtype(15.0) * t4) * hv1
        return val, der

    @wp.func
    def crossing(x0: dtype, v0: dtype, a0: dtype, x1: dtype, v1: dtype, a1: dtype, h: dtype, target: dtype):
        """Time into the step of length h at which the quintic Hermite through both ends meets
        target, and the rate there."""
        th = wp.clamp((target - x0) / (x1 - x0), zero, one)
        hv0 = h * v0
        hv1 = h * v1
        hha0 = h * h * a0
        hha1 = h * h * a1
        for it in range(5):
            val, der = quintic(th, x0, hv0, hha0, x1, hv1, hha1)
            if der != zero:
                th = wp.clamp(th - (val - target) / der, zero, one)
        val, der = quintic(th, x0, hv0, hha0, x1, hv1, hha1)
        return th * h, der / h

    @wp.func
    def event_kind(mode_k: int, x_end: dtype, p: Params) -> int:
        """What a hinge in mode_k ending a piece at x_end meets: MODE_LATCHED (past the latch
        zone's edge), MODE_STOPPED (below the fold stop) or MODE_FREE (nothing; also for a
        hinge already held)."""
        if mode_k == MODE_FREE:
            if x_end >= p.latch_at:
                return MODE_LATCHED
            if x_end < p.phi_min:
                return MODE_STOPPED
        return MODE_FREE

    @wp.func
    def crossing_times(
        x: vec, v: vec, a: vec, xn: vec, vn: vec, mode: ivec, rem: dtype, lock: ivec, ld: Loads, p: Params
    ):
        """The crossings of a segment of length rem from (x, v, accelerations a) to (xn, vn):
        per hinge the time into it and the rate (zero where none), and the first time."""
        an, an_b, an_p, an_lam = solve(xn, vn, lock, 0, vec(), ld, vec2(zero, zero), p)
        taus = vec()
        vels = vec()
        first_tau = rem
        for k in range(n):
            kind = event_kind(mode[k], xn[k], p)
            if kind != MODE_FREE:
                target = p.phi_min
                if kind == MODE_LATCHED:
                    target = p.latch_at
                tau, vel = crossing(x[k], v[k], a[k], xn[k], vn[k], an[k], rem, target)
                taus[k] = tau
                vels[k] = vel
                if tau < first_tau:
                    first_tau = tau
        return taus, vels, first_tau

    @wp.func
    def net_work(work: vec3, wk: vec3, impact: dtype) -> dtype:
        """The net work on the ring since the control step's start: the cable's on the hinges
        less friction and impacts, with a segment's works wk not yet booked."""
        return work[0] + wk[0] - work[1] - wk[1] - impact

    @wp.func
    def energy_scale(x: vec, v: vec, vb: vec2, x0: vec, v0: vec, vb0: vec2, net: dtype, p: Params):
        """(1, or less where the state (x, v) holds more kinetic energy than the ring had at the
        control step's start (x0, v0) plus the net work since (the cable's on the hinges less
        friction and impact losses), with ENERGY_TOL slack: the factor that brings its rates
        back; the kinetic energy so bounded). Near straight the closure is ill-conditioned and
        in float32 a piece can whip the last free hinges far faster than the energy the ring
        has; their latch record is then scaled down to it."""
        pm0, mom0, ke0 = momenta(x0, v0, vb0, p)
        pm, mom, ke = momenta(x, v, vb, p)
        allowed = wp.max(ke0 + net, zero) * (one + p.energy_tol)
        if ke > allowed and ke > tiny:
            return wp.sqrt(allowed / ke), allowed
        return one, ke

    @wp.func
    def place_events(
        xs: vec,
        vs: vec,
        vbs: vec2,
        net: dtype,
        xn: vec,
        mode: ivec,
        taus: vec,
        vels: vec,
        first_tau: dtype,
        x_start: vec,
        v_start: vec,
        vb_start: vec2,
        lock: ivec,
        ld: Loads,
        p: Params,
    ):
        """At the first crossing, the segment redone up to it ending at (xs, vs, vbs) with the
        net work `net` since the step's start: which hinges meet their event there (the first
        one and those within the event window after it), per hinge (MODE_LATCHED: latches,
        MODE_STOPPED: stops, MODE_FREE: neither), their times into the segment and rates, their
        accelerations (latch records only) and the ring's kinetic energy there."""
        hit = ivec()
        ke_event = zero
        t_hit = taus
        v_hit = vels
        accs = vec()
        acc_s = vec()
        n_latching = int(0)
        for k in range(n):
            if event_kind(mode[k], xn[k], p) == MODE_LATCHED:
                n_latching = n_latching + 1
        rate_scale = one
        if n_latching > 0:
            acc_s, ab_s, pw_s, lam_s = solve(xs, vs, lock, 0, vec(), ld, vec2(zero, zero), p)
            rate_scale, ke_event = energy_scale(xs, vs, vbs, x_start, v_start, vb_start, net, p)
        for k in range(n):
            kind = event_kind(mode[k], xn[k], p)
            if kind != MODE_FREE:
                target = p.phi_min
                if kind == MODE_LATCHED:
                    target = p.latch_at
                # one Newton step from the re-integrated state for the time; its rate is that
                # state's (the accelerations right at straight are ill-conditioned, and the step
                # is tiny)
                dtau = zero
                if vs[k] != zero:
                    dtau = (target - xs[k]) / vs[k]
                if dtau <= p.event_window or taus[k] <= first_tau:
                    hit[k] = kind
                    t_hit[k] = first_tau + dtau
                    v_hit[k] = vs[k] * rate_scale
                    accs[k] = acc_s[k]
        return hit, t_hit, v_hit, accs, ke_event

    @wp.func
    def events_at_end(
        xn: vec,
        vn: vec,
        vbn: vec2,
        net: dtype,
        mode: ivec,
        vels: vec,
        x_start: vec,
        v_start: vec,
        vb_start: vec2,
        p: Params,
    ):
        """A finishing segment's events, placed where it ends (by interpolation only): per hinge
        the event met, the rates (latches bounded by the ring's energy) and that energy."""
        hit = ivec()
        v_hit = vels
        rate_scale, ke_event = energy_scale(xn, vn, vbn, x_start, v_start, vb_start, net, p)
        for k in range(n):
            kind = event_kind(mode[k], xn[k], p)
            if kind != MODE_FREE:
                hit[k] = kind
                if kind == MODE_LATCHED:
                    v_hit[k] = vels[k] * rate_scale
        return hit, v_hit, ke_event

    @wp.func
    def latch_record(tau: dtype, vel: dtype, acc: dtype, room: dtype, ke: dtype, p: Params):
        """A hinge met the zone's edge at tau (into the segment) at rate vel, accelerating at acc,
        the ring holding kinetic energy ke: its latch time and rate, extrapolated on to straight
        under uniform acceleration when that arrives within the control step (room: the step's
        time left at the segment's start). The rate gained there is at most what the ring's
        whole kinetic energy would give the section alone (mu at the edge; near straight the
        accelerations are ill-conditioned). Otherwise (a hinge that creeps in, or stops inside
        the zone) the record is the edge's: never outside the step (a slow hinge's Newton step
        onto the edge can overshoot it)."""
        t_edge = wp.clamp(tau, zero, room)
        if vel > zero:
            zone = p.phi_latch - p.latch_at
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(p.latch_at, p)
            gain = wp.min(dtype(2.0) * acc * zone, dtype(2.0) * ke / mu)
            v_pi = wp.sqrt(wp.max(vel * vel + gain, zero))
            if v_pi > zero:
                t_pi = t_edge + dtype(2.0) * zone / (vel + v_pi)
                if t_pi <= room:
                    return t_pi, v_pi
        return t_edge, wp.max(vel, zero)

    @wp.func
    def record_latches(
        i: int,
        hit: ivec,
        taus: vec,
        vels: vec,
        accs: vec,
        ke_event: dtype,
        mode: ivec,
        t_seg: dtype,
        t_step_end: dtype,
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
        p: Params,
    ):
        """The hinges hit take their new modes; each latching one gets its record (the segment
        starting at t_seg), itself as its group. Returns the modes and the first latching hinge
        (-1 if none) with its time into the segment and rate."""
        out = mode
        first_k = int(-1)
        first_tau = zero
        first_vel = zero
        room = t_step_end - t_seg
        for k in range(n):
            if hit[k] == MODE_LATCHED:
                out[k] = MODE_LATCHED
                tau_k, vel_k = latch_record(taus[k], vels[k], accs[k], room, ke_event, p)
                t_latch_s[i, k] = t_seg + tau_k
                phidot_latch_rad_s[i, k] = vel_k
                latch_group[i, k] = k
                if first_k < 0 or tau_k < first_tau:
                    first_k = k
                    first_tau = tau_k
                    first_vel = vel_k
            elif hit[k] == MODE_STOPPED:
                out[k] = MODE_STOPPED
        return out, first_k, first_tau, first_vel

    @wp.func
    def half_plane(mode: ivec):
        """Do the unlatched sections lie in a closed half-plane of directions?

        Returns (0, -1, -1): no; (1, -1, -1): in an open half-plane (all must be straight);
        (2, i, j): on the closed half-plane bounded by the antipodal pair i, j (the others must be).
        """
        first = int(-1)
        last = int(-1)
        gmax = int(0)
        gstart = int(-1)
        for k in range(n):
            if mode[k] != MODE_LATCHED:
                if first < 0:
                    first = k
                else:
                    if k - last > gmax:
                        gmax = k - last
                        gstart = last
                last = k
        if first < 0:
            return int(0), int(-1), int(-1)
        if first + n - last > gmax:
            gmax = first + n - last
            gstart = last
        if 2 * gmax > n:
            return int(1), int(-1), int(-1)
        if 2 * gmax == n:
            return int(2), gstart, (gstart + half_n) % n
        return int(0), int(-1), int(-1)

    @wp.func
    def latch_group(
        i: int,
        old: ivec,
        mode: ivec,
        first_k: int,
        t_first: dtype,
        v_first: dtype,
        t_latch_s: wp.array2d(dtype=dtype),
        phidot_latch_rad_s: wp.array2d(dtype=dtype),
        latch_group: wp.array2d(dtype=wp.int32),
    ) -> ivec:
        """After a latch (first_k the first hinge, at time t_first and rate v_first): if the free
        sections lie in a closed half-plane of directions, the closure holds them straight and
        they latch with it (an antipodal pair on the half-plane's edge keeps one degree of
        freedom). One record for the group: the first hinge's."""
        out = mode
        kind0, ai, aj = half_plane(old)
        kind, bi, bj = half_plane(out)
        if kind != 0:
            for k in range(n):
                if out[k] != MODE_LATCHED and (kind == 1 or (k != bi and k != bj)):
                    out[k] = MODE_LATCHED
        if kind != 0 or kind0 != 0:
            # an antipodal pair that crossed together is one group too
            for k in range(n):
                if old[k] != MODE_LATCHED and out[k] == MODE_LATCHED:
                    t_latch_s[i, k] = t_first
                    phidot_latch_rad_s[i, k] = v_first
                    latch_group[i, k] = first_k
        return out

    @wp.func
    def plastic_impact(x: vec, v: vec, vb: vec2, old: ivec, mode: ivec, lock_before: ivec, ld: Loads, p: Params):
        """The events' perfectly plastic impact where the hinges are: the velocities put on the
        closure as they came (the old locks, so that the impact does not depend on where the
        chain is cut), then the generalized momenta of the free coordinates (and a floating
        ring's linear momentum) kept under the new locks; then, at rest, the newly held hinges
        onto straight or the stop, the free angles closing the ring. Returns the state and the
        kinetic energies before and after."""
        pmq, momq, ke_before = momenta(x, v, vb, p)
        lock = locks_of(mode)
        xi, vc = project(x, v, lock_before, lock_before, 1, p)
        pm, mom, ke_unused = momenta(xi, vc, vb, p)
        vi, vbi, pw, lam = solve(xi, vc, lock, 1, pm, ld, mom, p)
        for k in range(n):
            if old[k] != mode[k]:
                if mode[k] == MODE_LATCHED:
                    xi[k] = p.phi_latch
                else:
                    xi[k] = p.phi_min
        xo, vo = project(xi, vi, lock, lock, PROJECTION_PASSES_EVENT, p)
        pm2, mom2, ke_after = momenta(xo, vo, vbi, p)
        return xo, vo, vbi, lock, ke_before, ke_after

    @wp.func
    def release_stopped(x: vec, v: vec, mode: ivec, ld: Loads, p: Params) -> ivec:
        """The hinge modes with the stopped hinges that, freed, would open released."""
        out = mode
        n_stopped = int(0)
        for k in range(n):
            if mode[k] == MODE_STOPPED:
                n_stopped = n_stopped + 1
        if n_stopped > 0:
            only_latched = ivec()
            for k in range(n):
                if mode[k] == MODE_LATCHED:
                    only_latched[k] = 1
            acc, ab, pw, lam = solve(x, v, only_latched, 0, vec(), ld, vec2(zero, zero), p)
            for k in range(n):
                if mode[k] == MODE_STOPPED and acc[k] > zero:
                    out[k] = MODE_FREE
        return out

    return RingEventFuncs(
        quintic,
        crossing,
        event_kind,
        crossing_times,
        net_work,
        energy_scale,
        place_events,
        events_at_end,
        latch_record,
        record_latches,
        half_plane,
        latch_group,
        plastic_impact,
        release_stopped,
    )
