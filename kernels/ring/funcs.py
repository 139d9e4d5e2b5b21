"""The ring's dynamics as Warp functions, built per (scalar type, N) (docs/model.md sections 2.5-2.11).

One thread advances one ring; these are its building blocks, in the order a piece uses them:
- `loads_of`: the step's motor tensions, cable arms and friction (sections 2.6, 2.7);
- `section_terms`: a section's width, body coupling and inertia and their phi-derivatives (2.5);
- `solve`: the articulated-body solve of the chain with its loop closed, for accelerations or for
  the velocities of a plastic impact (2.8, 2.15), with `pinv_solve` for its 2 x 2 (2.9);
- `momenta`: generalized momenta, linear momentum and kinetic energy (2.15, 2.17);
- `project`: the Gauss-Newton projection back onto the closure (2.10), `closure_gap` its residual;
- `piece_length` and `rk4`: RK4 over pieces of a substep, shorter while a hinge turns fast (2.11).
Vectors hold one value per section; an `ivec` lock is 1 where a coordinate is held (latched or
stopped), and `locks_of` makes it from the hinge modes.
"""

import functools
from typing import NamedTuple

import warp as wp

from kernels.ring.params import MAX_PIECES, MODE_FREE


class RingFuncs(NamedTuple):
    """The types, constants and functions of an N-section ring in one scalar type."""

    dtype: type
    n: int
    vec: type  # one value per section
    ivec: type  # one int per section (modes, locks)
    vec2: type  # in-plane
    vec3: type  # the three powers: hinge torques, friction, motor
    Params: type  # the kernels' constants (RingModel.kernel_params)
    Loads: type  # one control step's loads
    zero: object
    one: object
    half: object
    tiny: object
    loads_of: object
    locks_of: object
    section_terms: object
    pinv_solve: object
    solve: object
    momenta: object
    closure_gap: object
    project: object
    piece_length: object
    rk4: object


@functools.cache
def make_funcs(dtype, n: int) -> RingFuncs:
    """The Warp struct and functions of an N-section ring for one scalar type (cached)."""
    vec = wp.types.vector(length=n, dtype=dtype)
    ivec = wp.types.vector(length=n, dtype=wp.int32)
    vec2 = wp.types.vector(length=2, dtype=dtype)
    vec3 = wp.types.vector(length=3, dtype=dtype)

    @wp.struct
    class Params:
        a: dtype  # horizontal half length [m]
        h: dtype  # section height [m]
        k_diag: dtype  # b^2 - h^2/4 - a^2, precomputed in float64 (see section.py)
        m_h: dtype  # horizontal half rod mass [kg]
        m_d: dtype  # diagonal half rod mass [kg]
        m_body: dtype  # one vertical + the section's six half rods [kg]
        phi_latch: dtype
        phi_min: dtype
        dt_sub: dtype
        control_dt: dtype
        substeps: int
        clamped: int
        latch_at: dtype  # phi_latch - LATCH_ZONE_RAD: a hinge this straight latches [rad]
        cut_w: dtype  # eigenvalue cut-offs (CLOSURE_CUT) of the closure solve: relative
        floor_w: dtype  # and absolute, at its scale far from straight a^2 / m_body [1/kg]
        cut_g: dtype  # of the closure projection: relative
        floor_g: dtype  # and absolute, at its scale a^2 [m^2]
        event_window: dtype  # crossings this close after the first one happen with it [s]
        refine_zone: dtype  # pi - phi below which a substep may be cut finer [rad]
        refine_step: dtype  # largest angle a hinge may turn in one piece there [rad]
        piece_turn: dtype  # largest angle a hinge may turn in one piece elsewhere [rad]
        energy_tol: dtype  # ENERGY_TOL
        tension_max: dtype  # T_max [N]
        per_motor: int  # N / M: motor m drives sections m N/M .. (m + 1) N/M - 1
        ex: vec  # section directions
        ey: vec
        r_hb: vec  # top + bottom pulley radii [m]
        r_d: vec  # diagonal pulley radius [m]
        damper: dtype  # the passive damper at every V hinge, beside its friction [N m s]

    @wp.struct
    class Loads:
        """What drives and brakes the hinges during one control step, per section."""

        tension: vec  # tension at the section's cable's motor [N]
        arm_hb: vec  # hinge torque per unit motor tension, top + bottom: r_i exp(-mu_p beta i) [m]
        arm_d: vec  # at the diagonal hinge [m]
        ch: vec  # viscous friction and dampers, top + bottom hinges [N m s]
        cd: vec  # diagonal hinge [N m s]

    zero = dtype(0.0)
    one = dtype(1.0)
    half = dtype(0.5)
    tiny = dtype(1e-280 if dtype == wp.float64 else 1e-30)

    @wp.func
    def loads_of(
        i: int,
        motor_tension_n: wp.array2d(dtype=dtype),
        friction_nms: wp.array3d(dtype=dtype),
        cable_terms: wp.array3d(dtype=dtype),
        p: Params,
    ):
        """Ring i's loads for this step: each section's motor tension T in [0, T_max] (a cable
        can only pull, the motor at most T_max), its cable arms and friction."""
        ld = Loads()
        for k in range(n):
            ld.tension[k] = wp.clamp(motor_tension_n[i, k // p.per_motor], zero, p.tension_max)
            ld.arm_hb[k] = cable_terms[i, k, 0]
            ld.arm_d[k] = cable_terms[i, k, 1]
            ld.ch[k] = friction_nms[i, k, 0] + friction_nms[i, k, 2] + p.damper + p.damper
            ld.cd[k] = friction_nms[i, k, 1] + p.damper
        return ld

    @wp.func
    def locks_of(mode: ivec) -> ivec:
        """1 where the hinge is held (latched or at the stop), 0 where it turns."""
        lock = ivec()
        for k in range(n):
            if mode[k] != MODE_FREE:
                lock[k] = 1
        return lock

    @wp.func
    def section_terms(phi: dtype, p: Params):
        """Width and its derivatives, the body's coupling b (along e, along the inward normal),
        its own inertia mu, their derivatives in phi, and psi'."""
        s = wp.sin(half * phi)
        c = wp.cos(half * phi)
        w = dtype(2.0) * p.a * s
        w1 = p.a * c
        w2 = -half * p.a * s
        g2 = p.k_diag + p.a * p.a * c * c  # (radial offset of the diagonal hinge)^2
        ig = one / wp.sqrt(g2)
        d = wp.sqrt(w * w + p.h * p.h)
        q = w * w1 * ig  # d(-g)/dphi * 4 = w w' / g
        dq = (w1 * w1 + w * w2) * ig + dtype(0.25) * q * q * ig
        m_e = dtype(2.0) * p.m_h + p.m_d
        b_e = m_e * w1
        b_n = p.m_h * p.a * s + dtype(0.25) * p.m_d * q
        db_e = m_e * w2
        db_n = half * p.m_h * p.a * c + dtype(0.25) * p.m_d * dq
        third = one / dtype(3.0)
        mu = dtype(2.0) * third * p.m_h * (half * p.a * p.a + dtype(1.5) * w1 * w1)
        mu = mu + third * p.m_d * (dtype(2.0) * w1 * w1 + dtype(0.125) * q * q)
        dmu = dtype(2.0) * p.m_h * w1 * w2 + third * p.m_d * (dtype(4.0) * w1 * w2 + dtype(0.25) * q * dq)
        dpsi = q / d
        return w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi

    @wp.func
    def pinv_solve(sxx: dtype, sxy: dtype, syy: dtype, r: vec2, cut: dtype, floor: dtype) -> vec2:
        """x = S^+ r for a symmetric positive semi-definite 2 x 2 S; eigenvalues below cut times
        the largest, or below floor (rounding noise at the physical scale), count as zero."""
        tr = sxx + syy
        if tr <= tiny or tr <= floor:
            return vec2(zero, zero)
        det = sxx * syy - sxy * sxy
        dd = wp.sqrt(dtype(0.25) * (sxx - syy) * (sxx - syy) + sxy * sxy)
        l1 = half * tr + dd
        if l1 <= floor:
            return vec2(zero, zero)
        l2 = det / l1
        if l2 > cut * l1 and l2 > floor:
            return vec2((syy * r[0] - sxy * r[1]) / det, (sxx * r[1] - sxy * r[0]) / det)
        ux = sxy
        uy = l1 - sxx
        vx = l1 - syy
        vy = sxy
        if vx * vx + vy * vy > ux * ux + uy * uy:
            ux = vx
            uy = vy
        nn = ux * ux + uy * uy
        if nn <= zero:
            return vec2(zero, zero)
        coef = (ux * r[0] + uy * r[1]) / (nn * l1)
        return vec2(coef * ux, coef * uy)

    @wp.func
    def solve(phi: vec, phid: vec, lock: ivec, momentum: int, tin: vec, ld: Loads, f_base: vec2, p: Params):
        """Articulated-body solve of the chain with its loop closed.

        momentum == 0: accelerations (phiddot, base acceleration) under the cable, friction and
        velocity terms; also the powers (hinge torques, friction, motor) and Lambda [N].
        momentum == 1: velocities from generalized momenta `tin` (per hinge) and `f_base` (total
        linear momentum), no velocity terms: an M-orthogonal projection onto the closure and the
        locks (a plastic impact). Locked coordinates get zero.
        """
        ixx = zero
        ixy = zero
        iyy = zero
        bpx = zero
        bpy = zero
        pxx = one  # d(bias)/d(Lambda): the cut's force Lambda enters at the chain's end
        pxy = zero
        pyx = zero
        pyy = one
        ux_ = vec()
        uy_ = vec()
        inv_d = vec()
        u0 = vec()
        rx_ = vec()
        ry_ = vec()
        sw = vec()
        cw = vec()
        pw_hinge = zero
        pw_fric = zero
        pw_motor = zero
        # backward: the articulated inertias and biases from the chain's end to its base
        for kk in range(n):
            k = n - 1 - kk
            if lock[k] != 0:
                ixx = ixx + p.m_body
                iyy = iyy + p.m_body
                continue
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(phi[k], p)
            ex = p.ex[k]
            ey = p.ey[k]
            vk = phid[k]
            vv = zero
            tau = zero
            if momentum == 0:
                vv = vk * vk
                tq = ld.tension[k] * (ld.arm_hb[k] + ld.arm_d[k] * dpsi)
                fr = ld.ch[k] + ld.cd[k] * dpsi * dpsi
                tau = tq - fr * vk
                pw_hinge = pw_hinge + tq * vk
                pw_fric = pw_fric + fr * vv
                # the motor reels in r_i dtheta_i at every pulley
                pw_motor = pw_motor + ld.tension[k] * (p.r_hb[k] + p.r_d[k] * dpsi) * vk
            else:
                tau = tin[k]
            sx = w1 * ex
            sy = w1 * ey
            cwk = w2 * vv
            cx = cwk * ex
            cy = cwk * ey
            bx = b_e * ex - b_n * ey  # inward normal = (-ey, ex)
            by = b_e * ey + b_n * ex
            btx = vv * (db_e * ex - db_n * ey)
            bty = vv * (db_e * ey + db_n * ex)
            isx = ixx * sx + ixy * sy
            isy = ixy * sx + iyy * sy
            dk = one / (mu + sx * isx + sy * isy)
            uxk = bx + isx
            uyk = by + isy
            icx = ixx * cx + ixy * cy
            icy = ixy * cx + iyy * cy
            uk = tau - half * dmu * vv - (sx * (icx + bpx) + sy * (icy + bpy))
            rxk = pxx * sx + pyx * sy
            ryk = pxy * sx + pyy * sy
            bpx = bpx + icx + btx + uxk * uk * dk
            bpy = bpy + icy + bty + uyk * uk * dk
            pxx = pxx - uxk * rxk * dk
            pxy = pxy - uxk * ryk * dk
            pyx = pyx - uyk * rxk * dk
            pyy = pyy - uyk * ryk * dk
            ixx = ixx + p.m_body - uxk * uxk * dk
            ixy = ixy - uxk * uyk * dk
            iyy = iyy + p.m_body - uyk * uyk * dk
            ux_[k] = uxk
            uy_[k] = uyk
            inv_d[k] = dk
            u0[k] = uk
            rx_[k] = rxk
            ry_[k] = ryk
            sw[k] = w1
            cw[k] = cwk
        # base: vertex 0 takes f_base + Lambda; clamped, it does not move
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
            fx = f_base[0] - bpx
            fy = f_base[1] - bpy
            a0x = jxx * fx + jxy * fy
            a0y = jxy * fx + jyy * fy
            x0xx = jxx * (one - pxx) - jxy * pyx
            x0xy = -jxx * pxy + jxy * (one - pyy)
            x0yx = jxy * (one - pxx) - jyy * pyx
            x0yy = -jxy * pxy + jyy * (one - pyy)
        # forward: the accelerations, each affine in Lambda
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
        for k in range(n):
            if lock[k] != 0:
                u0[k] = zero
                rx_[k] = zero
                ry_[k] = zero
                continue
            ex = p.ex[k]
            ey = p.ey[k]
            sx = sw[k] * ex
            sy = sw[k] * ey
            f = (u0[k] - (ux_[k] * ax + uy_[k] * ay)) * inv_d[k]
            yx = -(rx_[k] + xxx * ux_[k] + xyx * uy_[k]) * inv_d[k]
            yy = -(ry_[k] + xxy * ux_[k] + xyy * uy_[k]) * inv_d[k]
            ax = ax + sx * f + cw[k] * ex
            ay = ay + sy * f + cw[k] * ey
            xxx = xxx + sx * yx
            xxy = xxy + sx * yy
            xyx = xyx + sy * yx
            xyy = xyy + sy * yy
            wxx = wxx + sx * yx
            wxy = wxy + sx * yy
            wyx = wyx + sy * yx
            wyy = wyy + sy * yy
            u0[k] = f
            rx_[k] = yx
            ry_[k] = yy
        # closure: a_N - a_0 = (ax - a0x, ay - a0y) + W Lambda = 0; -W is positive semi-definite
        sxy = -half * (wxy + wyx)
        lam = pinv_solve(-wxx, sxy, -wyy, vec2(ax - a0x, ay - a0y), p.cut_w, p.floor_w)
        out = vec()
        for k in range(n):
            out[k] = u0[k] + rx_[k] * lam[0] + ry_[k] * lam[1]
        base = vec2(zero, zero)
        if p.clamped == 0:
            base = vec2(a0x + x0xx * lam[0] + x0xy * lam[1], a0y + x0yx * lam[0] + x0yy * lam[1])
        return out, base, vec3(pw_hinge, pw_fric, pw_motor), lam

    @wp.func
    def momenta(phi: vec, phid: vec, v0: vec2, p: Params):
        """Generalized momenta dT/dphidot_k, total linear momentum and kinetic energy."""
        vx = v0[0]
        vy = v0[1]
        lx = vec()
        ly = vec()
        sw = vec()
        pm = vec()
        ke = zero
        for k in range(n):
            w, w1, w2, b_e, b_n, db_e, db_n, mu, dmu, dpsi = section_terms(phi[k], p)
            ex = p.ex[k]
            ey = p.ey[k]
            bx = b_e * ex - b_n * ey
            by = b_e * ey + b_n * ex
            vk = phid[k]
            lx[k] = p.m_body * vx + bx * vk
            ly[k] = p.m_body * vy + by * vk
            bv = bx * vx + by * vy
            pm[k] = bv + mu * vk
            ke = ke + half * (p.m_body * (vx * vx + vy * vy) + mu * vk * vk) + vk * bv
            sw[k] = w1
            vx = vx + w1 * ex * vk
            vy = vy + w1 * ey * vk
        sx = zero
        sy = zero
        for kk in range(n):
            k = n - 1 - kk
            pm[k] = pm[k] + sw[k] * (p.ex[k] * sx + p.ey[k] * sy)
            sx = sx + lx[k]
            sy = sy + ly[k]
        return pm, vec2(sx, sy), ke

    @wp.func
    def closure_gap(phi: vec, p: Params) -> vec2:
        """sum_k w_k e_k: where the chain's end misses vertical 0 [m]."""
        gx = zero
        gy = zero
        for k in range(n):
            w = dtype(2.0) * p.a * wp.sin(half * phi[k])
            gx = gx + w * p.ex[k]
            gy = gy + w * p.ey[k]
        return vec2(gx, gy)

    @wp.func
    def project(phi: vec, phid: vec, lock: ivec, lock_v: ivec, passes: int, p: Params):
        """Gauss-Newton onto sum_k w_k e_k = 0 over the phi_k free in `lock`; with the last pass,
        the least-norm correction of the velocity rows over those free in `lock_v` (at that
        pass's angles: the last correction is far below the next piece's drift)."""
        x = phi
        v = phid
        for it in range(passes):
            last = it == passes - 1
            gx = zero
            gy = zero
            sxx = zero
            sxy = zero
            syy = zero
            hx = zero
            hy = zero
            txx = zero
            txy = zero
            tyy = zero
            sw = vec()
            for k in range(n):
                w1 = p.a * wp.cos(half * x[k])
                sw[k] = w1
                w = dtype(2.0) * p.a * wp.sin(half * x[k])
                ex = p.ex[k]
                ey = p.ey[k]
                gx = gx + w * ex
                gy = gy + w * ey
                ww = w1 * w1
                if lock[k] == 0:
                    sxx = sxx + ww * ex * ex
                    sxy = sxy + ww * ex * ey
                    syy = syy + ww * ey * ey
                if last and lock_v[k] == 0:
                    hx = hx + w1 * ex * v[k]
                    hy = hy + w1 * ey * v[k]
                    txx = txx + ww * ex * ex
                    txy = txy + ww * ex * ey
                    tyy = tyy + ww * ey * ey
            lam = pinv_solve(sxx, sxy, syy, vec2(gx, gy), p.cut_g, p.floor_g)
            lamv = vec2(zero, zero)
            if last:
                lamv = pinv_solve(txx, txy, tyy, vec2(hx, hy), p.cut_g, p.floor_g)
            for k in range(n):
                if lock[k] == 0:
                    x[k] = x[k] - sw[k] * (p.ex[k] * lam[0] + p.ey[k] * lam[1])
                if last and lock_v[k] == 0:
                    v[k] = v[k] - sw[k] * (p.ex[k] * lamv[0] + p.ey[k] * lamv[1])
        return x, v

    @wp.func
    def piece_length(x: vec, v: vec, mode: ivec, done: dtype, pieces: int, p: Params):
        """The next piece of the substep, `done` of it behind: (its length, 1 if it ends the
        substep). No free hinge may turn more than piece_turn in it, or refine_step near straight,
        down to dt_sub / MAX_PIECES; a remainder shorter than half a piece joins this one."""
        h_piece = p.dt_sub - done
        last = int(1)
        rate = zero  # the fastest free hinge's angle rate over its allowed turn per piece
        for k in range(n):
            if mode[k] == MODE_FREE:
                turn = p.piece_turn
                if p.phi_latch - x[k] < p.refine_zone:
                    turn = p.refine_step
                rate = wp.max(rate, wp.abs(v[k]) / turn)
        if rate * h_piece > one and pieces < MAX_PIECES:
            h_cut = wp.max(one / rate, p.dt_sub / dtype(MAX_PIECES))
            if done + dtype(1.5) * h_cut < p.dt_sub:
                h_piece = h_cut
                last = 0
        return h_piece, last

    @wp.func
    def rk4(x: vec, v: vec, pb: vec2, vb: vec2, lock: ivec, h: dtype, ld: Loads, p: Params):
        """One classical RK4 step of (phi, phidot, base position, base velocity, works); also
        the accelerations at its start (for the crossings' interpolation)."""
        nothing = vec()
        no_force = vec2(zero, zero)
        hh = half * h
        k1a, k1b, k1p, lam1 = solve(x, v, lock, 0, nothing, ld, no_force, p)
        x2 = x + hh * v
        v2 = v + hh * k1a
        k2a, k2b, k2p, lam2 = solve(x2, v2, lock, 0, nothing, ld, no_force, p)
        x3 = x + hh * v2
        v3 = v + hh * k2a
        k3a, k3b, k3p, lam3 = solve(x3, v3, lock, 0, nothing, ld, no_force, p)
        x4 = x + h * v3
        v4 = v + h * k3a
        k4a, k4b, k4p, lam4 = solve(x4, v4, lock, 0, nothing, ld, no_force, p)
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

    return RingFuncs(
        dtype,
        n,
        vec,
        ivec,
        vec2,
        vec3,
        Params,
        Loads,
        zero,
        one,
        half,
        tiny,
        loads_of,
        locks_of,
        section_terms,
        pinv_solve,
        solve,
        momenta,
        closure_gap,
        project,
        piece_length,
        rk4,
    )
