"""The ring's smooth dynamics with a thread per section, built per (scalar type, N)
(docs/model.md section 2.21).

The tiled step kernel runs one block of threads per ring: lane k < N holds section k's angle,
rate, mode and loads, and the lanes from N up hold nothing but take part in the block's
collective operations. What a serial pass through the chain needs of each section goes through
`Scratch`, a shared-memory tile of one `Packet` per lane that every lane then reads in the
chain's order. So each recursion and sum runs through the sections in the order the serial
kernel's (`funcs.py`) does, and gives its results to rounding. The per-section terms (the sines,
square roots and divisions) are computed by all lanes at once.

- `loads_of_lane`: the section's loads for the step (`funcs.loads_of`);
- `solve_lane`: the articulated-body solve (`funcs.solve`, accelerations only);
- `rk4_lane`: one RK4 step (`funcs.rk4`);
- `project_lane`: one Gauss-Newton pass onto the closure with the velocity rows (`funcs.project`);
- `piece_length_lane`, `events_ahead_lane`, `release_stopped_lane`, `count_lanes`: the piece's
  length, its events, the fold stop's release, and counts over the ring;
- `share`, `gather`: a packet per lane into the scratch; the whole ring's vectors from it (for
  the events, which run the serial functions of `events.py`); `block_barrier`: the block waits.
"""

import functools
from typing import NamedTuple

import warp as wp

from kernels.ring.events import make_event_funcs
from kernels.ring.funcs import make_funcs
from kernels.ring.params import MAX_PIECES, MODE_FREE, MODE_LATCHED, MODE_STOPPED, PROJECTION_PASSES_SMOOTH

PACKET_LENGTH = 16


class RingLaneFuncs(NamedTuple):
    """The types and functions of an N-section ring's tiled kernel in one scalar type."""

    block_dim: int  # threads per ring: N rounded up to whole warps
    Packet: type
    Scratch: type
    SectionLoads: type
    loads_of_lane: object
    share: object
    gather: object
    count_lanes: object
    solve_lane: object
    rk4_lane: object
    project_lane: object
    piece_length_lane: object
    events_ahead_lane: object
    release_stopped_lane: object


@wp.func_native("WP_TILE_SYNC();")
def block_barrier():
    """Every thread of the block waits here for the others (CUDA: __syncthreads)."""
    ...


def block_dim_of(n: int) -> int:
    """Threads per ring in the tiled kernel: a lane per section, in whole warps of 32."""
    return 32 * ((n + 31) // 32)


@functools.cache
def make_lane_funcs(dtype, n: int) -> RingLaneFuncs:
    """The lane functions of an N-section ring for one scalar type (cached)."""
    if PROJECTION_PASSES_SMOOTH != 1:
        raise ValueError("project_lane makes the one Gauss-Newton pass of a smooth piece")
    f = make_funcs(dtype, n)
    ev = make_event_funcs(dtype, n)
    vec, vec2, vec3, Params = f.vec, f.vec2, f.vec3, f.Params
    zero, one, half = f.zero, f.one, f.half
    section_terms, pinv_solve, event_kind = f.section_terms, f.pinv_solve, ev.event_kind
    block = block_dim_of(n)
    Packet = wp.types.vector(length=PACKET_LENGTH, dtype=dtype)
    Scratch = wp.tile(dtype=Packet, shape=(block,))

    @wp.struct
    class SectionLoads:
        """One section's share of funcs.Loads, and its direction and pulley radii (read once per
        step, not indexed out of Params in every phase)."""

        tension: dtype
        arm_hb: dtype
        arm_d: dtype
        ch: dtype
        cd: dtype
        ex: dtype
        ey: dtype
        r_hb: dtype
        r_d: dtype

    @wp.func
    def loads_of_lane(
        i: int,
        k: int,
        motor_tension_n: wp.array2d(dtype=dtype),
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        p: Params,
    ) -> SectionLoads:
        """Section k's loads for this step, as funcs.loads_of gives them (zero on lanes past N)."""
        ld = SectionLoads()
        if k < n:
            ld.tension = wp.clamp(motor_tension_n[i, k // p.per_motor], zero, p.tension_max)
            ld.arm_hb = cable_terms[i, k, 0]
            ld.arm_d = cable_terms[i, k, 1]
            ld.ch = friction_nms[i, k, 0] + friction_nms[i, k, 2] + p.damper + p.damper
            ld.cd = friction_nms[i, k, 1] + p.damper
            ld.ex = p.ex[k]
            ld.ey = p.ey[k]
            ld.r_hb = p.r_hb[k]
            ld.r_d = p.r_d[k]
        return ld

    @wp.func
    def share(s: Scratch, value: Packet):
        """Every lane's packet into the scratch, once every lane has done reading it (a register
        tile's assignment only waits after writing)."""
        block_barrier()
        wp.tile_assign(s, wp.tile(value, preserve_type=True), (0,))

    @wp.func
    def gather(s: Scratch, j: int):
        """Component j of every section's packet, as the serial kernel's vector."""
        out = vec()
        for k in range(n):
            out[k] = wp.tile_extract(s, k)[j]
        return out

    @wp.func
    def count_lanes(flag: int) -> int:
        """The number of lanes whose flag is 1 (the same on every lane)."""
        return wp.tile_sum(wp.tile(flag))[0]

    @wp.func
    def solve_lane(
        phi: dtype,
        phid: dtype,
        lock: int,
        ld: SectionLoads,
        p: Params,
        k: int,
        s: Scratch,
    ):
        """funcs.solve for the accelerations (momentum == 0): this section's phiddot, and, the same
        on every lane, the base acceleration, the powers and Lambda."""
        # every section's terms at once; packet 0 marks a held section (or a lane past N)
        pk = Packet()
        if k < n and lock == 0:
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(phi, p)
            ex = ld.ex
            ey = ld.ey
            vv = phid * phid
            tq = ld.tension * (ld.arm_hb + ld.arm_d * dpsi)
            fr = ld.ch + ld.cd * dpsi * dpsi
            tau = tq - fr * phid
            cwk = w2 * vv
            pk[0] = one
            pk[1] = w1 * ex
            pk[2] = w1 * ey
            pk[3] = cwk * ex
            pk[4] = cwk * ey
            pk[5] = b_e * ex - b_n * ey  # inward normal = (-ey, ex)
            pk[6] = b_e * ey + b_n * ex
            pk[7] = vv * (db_e * ex - db_n * ey)
            pk[8] = vv * (db_e * ey + db_n * ex)
            pk[9] = mu
            pk[10] = tau - half * dmu * vv
            pk[11] = tq * phid
            pk[12] = fr * vv
            # the motor reels in r_i dtheta_i at every pulley
            pk[13] = ld.tension * (ld.r_hb + ld.r_d * dpsi) * phid
        share(s, pk)
        own = pk  # the forward pass reuses this section's s_k and w''_k phidot_k^2 e_k
        # backward, in the chain's order: the articulated inertias and biases
        ixx = zero
        ixy = zero
        iyy = zero
        bpx = zero
        bpy = zero
        pxx = one  # d(bias)/d(Lambda): the cut's force Lambda enters at the chain's end
        pxy = zero
        pyx = zero
        pyy = one
        pw_hinge = zero
        pw_fric = zero
        pw_motor = zero
        my_ux = zero
        my_uy = zero
        my_d = zero
        my_u = zero
        my_rx = zero
        my_ry = zero
        for kk in range(n):
            j = n - 1 - kk
            q = wp.tile_extract(s, j)
            if q[0] == zero:
                ixx = ixx + p.m_body
                iyy = iyy + p.m_body
                continue
            pw_hinge = pw_hinge + q[11]
            pw_fric = pw_fric + q[12]
            pw_motor = pw_motor + q[13]
            sx = q[1]
            sy = q[2]
            cx = q[3]
            cy = q[4]
            isx = ixx * sx + ixy * sy
            isy = ixy * sx + iyy * sy
            dk = one / (q[9] + sx * isx + sy * isy)
            uxk = q[5] + isx
            uyk = q[6] + isy
            icx = ixx * cx + ixy * cy
            icy = ixy * cx + iyy * cy
            uk = q[10] - (sx * (icx + bpx) + sy * (icy + bpy))
            rxk = pxx * sx + pyx * sy
            ryk = pxy * sx + pyy * sy
            bpx = bpx + icx + q[7] + uxk * uk * dk
            bpy = bpy + icy + q[8] + uyk * uk * dk
            pxx = pxx - uxk * rxk * dk
            pxy = pxy - uxk * ryk * dk
            pyx = pyx - uyk * rxk * dk
            pyy = pyy - uyk * ryk * dk
            ixx = ixx + p.m_body - uxk * uxk * dk
            ixy = ixy - uxk * uyk * dk
            iyy = iyy + p.m_body - uyk * uyk * dk
            if j == k:
                my_ux = uxk
                my_uy = uyk
                my_d = dk
                my_u = uk
                my_rx = rxk
                my_ry = ryk
        # base: vertex 0 takes Lambda; clamped, it does not move
        a0x = zero
        a0y = zero
        x0xx = zero
        x0xy = zero
        x0yx = zero
        x0yy = zero
        if p.clamped == 0:
            idet = one / (ixx * iyy - ixy * ixy)
            jxx = iyy * idet
            jxy = -ixy * idet
            jyy = ixx * idet
            fx = zero - bpx
            fy = zero - bpy
            a0x = jxx * fx + jxy * fy
            a0y = jxy * fx + jyy * fy
            x0xx = jxx * (one - pxx) - jxy * pyx
            x0xy = -jxx * pxy + jxy * (one - pyy)
            x0yx = jxy * (one - pxx) - jyy * pyx
            x0yy = -jxy * pxy + jyy * (one - pyy)
        # forward, in the chain's order: the accelerations, each affine in Lambda
        pk = Packet()
        if k < n and lock == 0:
            pk[0] = one
            pk[1] = own[1]
            pk[2] = own[2]
            pk[3] = my_ux
            pk[4] = my_uy
            pk[5] = my_d
            pk[6] = my_u
            pk[7] = my_rx
            pk[8] = my_ry
            pk[9] = own[3]
            pk[10] = own[4]
        share(s, pk)
        ax = a0x
        ay = a0y
        xxx = x0xx
        xxy = x0xy
        xyx = x0yx
        xyy = x0yy
        wxx = zero  # sum_k s_k y_k^T = d(a_N - a_0)/d(Lambda)
        wxy = zero
        wyx = zero
        wyy = zero
        my_f = zero
        my_yx = zero
        my_yy = zero
        for j in range(n):
            q = wp.tile_extract(s, j)
            if q[0] == zero:
                continue
            sx = q[1]
            sy = q[2]
            fj = (q[6] - (q[3] * ax + q[4] * ay)) * q[5]
            yx = -(q[7] + xxx * q[3] + xyx * q[4]) * q[5]
            yy = -(q[8] + xxy * q[3] + xyy * q[4]) * q[5]
            ax = ax + sx * fj + q[9]
            ay = ay + sy * fj + q[10]
            xxx = xxx + sx * yx
            xxy = xxy + sx * yy
            xyx = xyx + sy * yx
            xyy = xyy + sy * yy
            wxx = wxx + sx * yx
            wxy = wxy + sx * yy
            wyx = wyx + sy * yx
            wyy = wyy + sy * yy
            if j == k:
                my_f = fj
                my_yx = yx
                my_yy = yy
        # closure: a_N - a_0 = (ax - a0x, ay - a0y) + W Lambda = 0; -W is positive semi-definite
        sxy = -half * (wxy + wyx)
        lam = pinv_solve(-wxx, sxy, -wyy, vec2(ax - a0x, ay - a0y), p.cut_w, p.floor_w)
        acc = my_f + my_yx * lam[0] + my_yy * lam[1]
        base = vec2(zero, zero)
        if p.clamped == 0:
            base = vec2(a0x + x0xx * lam[0] + x0xy * lam[1], a0y + x0yx * lam[0] + x0yy * lam[1])
        return acc, base, vec3(pw_hinge, pw_fric, pw_motor), lam

    @wp.func
    def rk4_lane(
        x: dtype, v: dtype, pb: vec2, vb: vec2, lock: int, h: dtype, ld: SectionLoads, p: Params, k: int, s: Scratch
    ):
        """funcs.rk4 for this section (the base and the works the same on every lane)."""
        hh = half * h
        k1a, k1b, k1p, lam1 = solve_lane(x, v, lock, ld, p, k, s)
        x2 = x + hh * v
        v2 = v + hh * k1a
        k2a, k2b, k2p, lam2 = solve_lane(x2, v2, lock, ld, p, k, s)
        x3 = x + hh * v2
        v3 = v + hh * k2a
        k3a, k3b, k3p, lam3 = solve_lane(x3, v3, lock, ld, p, k, s)
        x4 = x + h * v3
        v4 = v + h * k3a
        k4a, k4b, k4p, lam4 = solve_lane(x4, v4, lock, ld, p, k, s)
        sixth = h / dtype(6.0)
        xn = x + sixth * (v + dtype(2.0) * (v2 + v3) + v4)
        vn = v + sixth * (k1a + dtype(2.0) * (k2a + k3a) + k4a)
        vb2 = vb + hh * k1b
        vb3 = vb + hh * k2b
        vb4 = vb + h * k3b
        pbn = pb + sixth * (vb + dtype(2.0) * (vb2 + vb3) + vb4)
        vbn = vb + sixth * (k1b + dtype(2.0) * (k2b + k3b) + k4b)
        wk = sixth * (k1p + dtype(2.0) * (k2p + k3p) + k4p)
        return xn, vn, pbn, vbn, wk, k1a

    @wp.func
    def project_lane(x: dtype, v: dtype, lock: int, ld: SectionLoads, p: Params, k: int, s: Scratch):
        """funcs.project with one pass, the velocity rows over the same free hinges."""
        pk = Packet()
        w1 = zero
        ex = zero
        ey = zero
        free = k < n and lock == 0
        if k < n:
            w1 = p.a * wp.cos(half * x)
            w = dtype(2.0) * p.a * wp.sin(half * x)
            ex = ld.ex
            ey = ld.ey
            pk[0] = w * ex
            pk[1] = w * ey
            if free:
                ww = w1 * w1
                pk[2] = ww * ex * ex
                pk[3] = ww * ex * ey
                pk[4] = ww * ey * ey
                pk[5] = w1 * ex * v
                pk[6] = w1 * ey * v
        share(s, pk)
        gx = zero
        gy = zero
        sxx = zero
        sxy = zero
        syy = zero
        hx = zero
        hy = zero
        for j in range(n):
            q = wp.tile_extract(s, j)
            gx = gx + q[0]
            gy = gy + q[1]
            sxx = sxx + q[2]
            sxy = sxy + q[3]
            syy = syy + q[4]
            hx = hx + q[5]
            hy = hy + q[6]
        lam = pinv_solve(sxx, sxy, syy, vec2(gx, gy), p.cut_g, p.floor_g)
        lamv = pinv_solve(sxx, sxy, syy, vec2(hx, hy), p.cut_g, p.floor_g)
        xo = x
        vo = v
        if free:
            xo = x - w1 * (ex * lam[0] + ey * lam[1])
            vo = v - w1 * (ex * lamv[0] + ey * lamv[1])
        return xo, vo

    @wp.func
    def piece_length_lane(x: dtype, v: dtype, mode: int, done: dtype, pieces: int, p: Params, k: int):
        """funcs.piece_length (the same on every lane)."""
        rate_k = zero  # this hinge's angle rate over its allowed turn per piece
        if k < n and mode == MODE_FREE:
            turn = p.piece_turn
            if p.phi_latch - x < p.refine_zone:
                turn = p.refine_step
            rate_k = wp.abs(v) / turn
        rate = wp.tile_max(wp.tile(rate_k))[0]
        h_piece = p.dt_sub - done
        last = int(1)
        if rate * h_piece > one and pieces < MAX_PIECES:
            h_cut = wp.max(one / rate, p.dt_sub / dtype(MAX_PIECES))
            if done + dtype(1.5) * h_cut < p.dt_sub:
                h_piece = h_cut
                last = 0
        return h_piece, last

    @wp.func
    def events_ahead_lane(xn: dtype, mode: int, p: Params, k: int) -> int:
        """How many free hinges end the piece past the latch zone's edge or below the stop."""
        flag = int(0)
        if k < n and event_kind(mode, xn, p) != MODE_FREE:
            flag = 1
        return count_lanes(flag)

    @wp.func
    def release_stopped_lane(x: dtype, v: dtype, mode: int, ld: SectionLoads, p: Params, k: int, s: Scratch) -> int:
        """events.release_stopped for this hinge."""
        stopped = int(0)
        if k < n and mode == MODE_STOPPED:
            stopped = 1
        out = mode
        if count_lanes(stopped) > 0:
            only_latched = int(0)
            if mode == MODE_LATCHED:
                only_latched = 1
            acc, ab, pw, lam = solve_lane(x, v, only_latched, ld, p, k, s)
            if stopped == 1 and acc > zero:
                out = MODE_FREE
        return out

    return RingLaneFuncs(
        block,
        Packet,
        Scratch,
        SectionLoads,
        loads_of_lane,
        share,
        gather,
        count_lanes,
        solve_lane,
        rk4_lane,
        project_lane,
        piece_length_lane,
        events_ahead_lane,
        release_stopped_lane,
    )
