# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The bilateral loop's cycles, compiled (docs/bilateral.md).

:func:`run_cycles` runs :meth:`hil.bilateral.BilateralLoop.run` cycle by cycle: the same
stages in the same order, with the same floating-point operations in the same order as the
plain-Python loop it replaced (recordings are identical), without per-cycle allocations. The
drives (``Drive.sample``/``Drive.command``), the link (``DelayLine.py_push``/``py_receive``)
and the delay estimator (``update``) are called through their Python APIs; the DOB/RFOB of both
axes and of the slave model (``RobotSide``) and the DelayShaper through their C entries; the
operator script, the force reference, the environment RLS, the Smith history and the CDOB are
plain C here. Units are SI throughout ([m], [m/s], [N], [s]).
"""
from libc.math cimport NAN, fabs, isfinite

import numpy as np

from estimator_cy._control cimport DelayShaper, RobotSide

# architectures and compensations (the config's names, mapped by hil.bilateral)
cdef enum:
    ARCH_FOUR_CHANNEL = 0
    ARCH_POSITION_FORCE = 1
    ARCH_FORCE = 2
    COMP_NONE = 0
    COMP_CDOB = 1
    COMP_SMITH = 2
    COMP_SMITH_ADAPTIVE = 3

ARCH_CODES = {"four_channel": ARCH_FOUR_CHANNEL, "position_force": ARCH_POSITION_FORCE,
              "force": ARCH_FORCE}
COMP_CODES = {"none": COMP_NONE, "cdob": COMP_CDOB, "smith": COMP_SMITH,
              "smith_adaptive": COMP_SMITH_ADAPTIVE}


# columns of a recorded row (len(hil.bilateral.COLUMNS))
cdef Py_ssize_t REC_WIDTH = 23


cdef inline double _fmod(double x, double v, double ke, double be, double xe,
                         double side) noexcept nogil:
    """The environment model's reaction force [N] at x [m], v [m/s] (0 without a model)."""
    cdef double pen
    if not ke > 0.0:
        return 0.0
    pen = side * (x - xe)
    if pen > 0.0:
        return side * (ke * pen + be * side * v)
    return 0.0


cdef inline double _lag_samples(double delay, double ts, Py_ssize_t n) noexcept nogil:
    """The history's read-back lag [samples]: delay / ts clamped to [0, n - 2] (as
    ``History.at``; a non-finite delay reads the newest sample)."""
    cdef double d = delay / ts
    if not isfinite(d):
        return 0.0
    if 0.0 > d:
        d = 0.0
    if n - 2.0 < d:
        d = n - 2.0
    return d


cdef inline Py_ssize_t _ring(Py_ssize_t i, Py_ssize_t n) noexcept nogil:
    """i modulo n, non-negative (the ring index of the Smith history)."""
    i = i % n
    return i + n if i < 0 else i


cdef inline double _history_slots(double delay, double ts, Py_ssize_t head, Py_ssize_t hn,
                                  Py_ssize_t* ia, Py_ssize_t* ib) noexcept nogil:
    """The two ring slots around ``delay`` [s] back from ``head`` (``ia`` the newer, ``ib`` the
    older) and the weight of the older one, for a linear interpolation (as ``History.at``)."""
    cdef double hd = _lag_samples(delay, ts, hn)
    cdef Py_ssize_t i = <Py_ssize_t>hd
    ia[0] = _ring(head - i, hn)
    ib[0] = _ring(head - i - 1, hn)
    return hd - i


def run_cycles(loop, should_stop):
    """Run ``loop`` (a :class:`hil.bilateral.BilateralLoop`) to its end or a stop; returns
    ``(outcome, stop_reason, rows)`` with the rows written into ``loop.rec``."""
    c, cfg = loop.c, loop.cfg
    m, s = loop.m, loop.s
    cdef double ts = loop.ts, mn = loop.mn
    cdef Py_ssize_t n = loop.n
    cdef int arch = ARCH_CODES[c.architecture]
    cdef int comp = COMP_CODES[c.compensation]
    cdef double kp = c.kp, kv = c.kv, kf = c.kf
    cdef double gc = c.cdob_cutoff_rad_s
    cdef double ac = gc * ts / (1.0 + gc * ts)
    cdef bint adaptive = comp == COMP_SMITH_ADAPTIVE
    cdef bint smith = comp == COMP_SMITH or comp == COMP_SMITH_ADAPTIVE
    cdef bint echo_src = c.delay_source == "echo"
    cdef bint fused = c.delay_source == "fused"
    cdef double fused_age = c.fused_max_age_s, t_rx = NAN
    cdef double thr = c.contact_threshold_N
    cdef double side = cfg.environment.side
    cdef double xe_true = cfg.environment.position_m
    cdef bint env_enabled = cfg.environment.enabled
    cdef double max_jump = cfg.estimator.max_jump_s
    cdef double m_lo = m.lo, m_hi = m.hi, s_lo = s.lo, s_hi = s.hi
    cdef double m_lim = m.force_limit, s_lim = s.force_limit
    cdef double mdamp = c.master_damping_1_s, kd = c.force_damping_1_s
    cdef double mcorr = c.model_correction_rad_s
    cdef double x_m0 = loop.x_m0
    # the force reference
    fr = c.force_reference
    cdef double fr_f = fr.f_ref_N, fr_t0 = fr.ramp_start_s, fr_ramp = fr.ramp_s
    # the operator: (t, x) points from (0, x_m0), a cursor instead of a bisection (t rises)
    op = loop.op
    cdef bint op_none = op.kind == "none"
    cdef double[::1] op_t = np.ascontiguousarray(op.t, dtype=float)
    cdef double[::1] op_x = np.ascontiguousarray(op.x, dtype=float)
    cdef Py_ssize_t op_n = op_t.shape[0], op_i = 0
    cdef double kh = op.kh, bh = op.bh
    # the axes' DOB/RFOB, the slave model's
    cdef RobotSide rm = m.robot, rs = s.robot
    cdef RobotSide mrob = loop.model_robot
    cdef bint has_mrob = mrob is not None
    cdef DelayShaper shaper = loop.shaper
    estimator = loop.estimator
    est_update = estimator.update if estimator is not None else None
    lpf_u, lpf_y = loop.lpf_u, loop.lpf_y
    cdef double lu_a = lpf_u.a, lu_y = lpf_u.y, ly_a = lpf_y.a, ly_y = lpf_y.y
    # the environment RLS (the loop's EnvironmentRLS: its prior, forgetting, P and theta)
    rls = loop.rls
    cdef double lam = rls.lam
    cdef double pr_ke = rls.prior[0], pr_be = rls.prior[1], pr_xe = rls.prior[2]
    cdef double th0 = rls.theta[0], th1 = rls.theta[1], th2 = rls.theta[2]
    cdef double P[3][3]
    cdef Py_ssize_t i, j
    for i in range(3):
        for j in range(3):
            P[i][j] = rls.P[i][j]
    cdef long rls_n = rls.samples
    cdef double pp0, pp1, pp2, den, g0, g1, g2, err, fy
    # the Smith history (the loop's History: x, v, f rings)
    hist = loop.hist
    cdef double[::1] hx = np.ascontiguousarray(hist.x, dtype=float)
    cdef double[::1] hv = np.ascontiguousarray(hist.v, dtype=float)
    cdef double[::1] hf = np.ascontiguousarray(hist.f, dtype=float)
    cdef Py_ssize_t hn = hist.n, head = hist.head, ia, ib
    cdef double frac, xh, vh, xn, vn
    # the link
    fwd, bwd = loop.fwd, loop.bwd
    fwd_push, fwd_receive = fwd.py_push, fwd.py_receive
    bwd_push, bwd_receive = bwd.py_push, bwd.py_receive
    cdef double[::1] fwd_out = fwd.out
    cdef double[::1] bwd_out = bwd.out
    fwd_pkt = np.zeros(5)
    bwd_pkt = np.zeros(8)
    cdef double[::1] fp_ = fwd_pkt
    cdef double[::1] bp_ = bwd_pkt
    cdef double[::1] d1 = np.ascontiguousarray(loop.d1, dtype=float)
    cdef double[::1] d2 = np.ascontiguousarray(loop.d2, dtype=float)
    cdef double[:, ::1] rec = loop.rec
    if rec.shape[0] < n or rec.shape[1] < REC_WIDTH:
        raise ValueError(f"loop.rec is {rec.shape[0]} x {rec.shape[1]}: the loop writes "
                         f"{n} x {REC_WIDTH}")
    # what each side last received
    cdef double rxm0 = x_m0, rxm1 = 0.0, rxm2 = 0.0, rxm3 = 0.0, rxm4 = NAN
    cdef double rxs0 = loop.x_s0, rxs1 = 0.0, rxs2 = 0.0, rxs3 = 0.0, rxs4 = NAN
    cdef double rxs5 = 0.0, rxs6 = 0.0, rxs7 = 0.0
    # the CDOB, the slave model, the delay
    cdef double cd_z = 0.0, cd_dx = 0.0, cd_dv = 0.0, cd_d
    cdef bint cd_init = False
    cdef double x_mod = loop.x_s0, v_mod = 0.0, a_model = 0.0
    cdef double delay = c.smith_delay_s, last_raw = NAN, u_s_cmd = 0.0
    cdef bint have_first = isfinite(loop.first_valid_s)
    cdef double t, x_m, x_s, v_m, v_s, fh_m, fh_s, a_s, u_s, echo, ke, be, xe
    cdef double x_r, v_r, f_r, rtt_true, sig, uf, yf, raw, lag, src
    cdef bint accept
    cdef double xp, vp, fpred, a_m, f_mod, f_ref, f_app, g, u_m
    cdef double xh_op, vh_op, t0, t1, x0, x1, f_h, f_m, f_s, f_env
    outcome, reason = "completed", ""
    cdef Py_ssize_t k = 0
    try:
        while k < n:
            loop.rows = k  # rows complete so far (what a drive error leaves on disk)
            t = k * ts
            if should_stop():
                outcome, reason = "interrupted", "interrupted"
                break
            fb_m = m.drive.sample()
            fb_s = s.drive.sample()
            x_m = fb_m.position_m
            x_s = fb_s.position_m
            if not (isfinite(x_m) and isfinite(x_s)):
                outcome, reason = "safety_stop", "non-finite position"
                break
            if not (m_lo <= x_m <= m_hi) or not (s_lo <= x_s <= s_hi):
                outcome, reason = "safety_stop", (
                    f"position limit: x_m {x_m:.4g} m, x_s {x_s:.4g} m at t {t:.3f} s")
                break
            rm.measure(x_m)
            rs.measure(x_s)
            v_m = rm.v
            v_s = rs.v
            fh_m = -rm.f_ext_est
            fh_s = -rs.f_ext_est
            # ---- slave side: the master's packet, the slave's control, the feedback
            if fwd_receive(t):
                rxm0, rxm1, rxm2, rxm3, rxm4 = (fwd_out[0], fwd_out[1], fwd_out[2],
                                                fwd_out[3], fwd_out[4])
            if arch == ARCH_FOUR_CHANNEL:
                a_s = 0.5 * (kp * (rxm0 - x_s) + kv * (rxm1 - v_s)) \
                    - 0.5 * kf * (rxm2 + fh_s) / mn
                u_s = mn * a_s
                echo = rxm1
            elif arch == ARCH_POSITION_FORCE:
                u_s = mn * (kp * (rxm0 - x_s) + kv * (rxm1 - v_s))
                echo = rxm1
            else:
                u_s = rxm3
                echo = rxm3
            if side * fh_s > thr:
                # RLS on f = Ke (x - x_e) + Be v, regressor (x_s, v_s, 1)
                fy = side * fh_s
                pp0 = P[0][0] * x_s + P[0][1] * v_s + P[0][2]
                pp1 = P[1][0] * x_s + P[1][1] * v_s + P[1][2]
                pp2 = P[2][0] * x_s + P[2][1] * v_s + P[2][2]
                den = lam + x_s * pp0 + v_s * pp1 + pp2
                g0 = pp0 / den
                g1 = pp1 / den
                g2 = pp2 / den
                err = fy - (th0 * x_s + th1 * v_s + th2)
                th0 = th0 + g0 * err
                th1 = th1 + g1 * err
                th2 = th2 + g2 * err
                P[0][0] = (P[0][0] - g0 * pp0) / lam
                P[0][1] = (P[0][1] - g0 * pp1) / lam
                P[0][2] = (P[0][2] - g0 * pp2) / lam
                P[1][0] = (P[1][0] - g1 * pp0) / lam
                P[1][1] = (P[1][1] - g1 * pp1) / lam
                P[1][2] = (P[1][2] - g1 * pp2) / lam
                P[2][0] = (P[2][0] - g2 * pp0) / lam
                P[2][1] = (P[2][1] - g2 * pp1) / lam
                P[2][2] = (P[2][2] - g2 * pp2) / lam
                rls_n += 1
            if rls_n < 50 or not th0 > 1.0:
                ke, be, xe = pr_ke, pr_be, pr_xe
            else:
                ke = th0
                be = 0.0 if 0.0 > th1 else th1
                xe = -th2 / th0
            bp_[0] = x_s
            bp_[1] = v_s
            bp_[2] = fh_s
            bp_[3] = echo
            bp_[4] = rxm4
            bp_[5] = ke
            bp_[6] = be
            bp_[7] = xe
            bwd_push(k, t, d2[k], bwd_pkt)
            # ---- master side: the slave's packet, the estimate, the compensation, control
            if bwd_receive(t):
                rxs0, rxs1, rxs2, rxs3 = bwd_out[0], bwd_out[1], bwd_out[2], bwd_out[3]
                rxs4, rxs5, rxs6, rxs7 = bwd_out[4], bwd_out[5], bwd_out[6], bwd_out[7]
                t_rx = t
            x_r = rxs0
            v_r = rxs1
            f_r = rxs2
            rtt_true = t - rxs4 if isfinite(rxs4) else NAN
            # the signal the slave echoes (v_m for bilateral, u_s for force control)
            sig = v_m if arch != ARCH_FORCE else u_s_cmd
            lu_y += lu_a * (sig - lu_y)
            uf = lu_y
            ly_y += ly_a * (rxs3 - ly_y)
            yf = ly_y
            raw = NAN
            if est_update is not None:
                lag = est_update(uf, yf)
                raw = lag * ts if isfinite(lag) else NAN
            if adaptive:
                if echo_src:
                    src = rtt_true
                    accept = isfinite(src)
                elif fused and isfinite(rtt_true) and t - t_rx <= fused_age:
                    # the echoed stamp, present and fresh; the correlation keeps its jump gate
                    src = rtt_true
                    accept = True
                    if isfinite(raw):
                        last_raw = raw
                else:
                    src = raw
                    accept = isfinite(raw) and (
                        not isfinite(last_raw) or fabs(raw - last_raw) <= max_jump)
                    if isfinite(raw):
                        last_raw = raw
                if accept and not have_first:
                    have_first = True
                    loop.first_valid_s = t
                delay = shaper.update(src if accept else NAN, accept, 0.0)
            if comp == COMP_CDOB:
                # d = LPF_gc(Mn a_mod + Mn gc v_r) - Mn gc v_r; Δv = ∫ d / Mn, Δx = ∫ Δv
                if not cd_init:
                    cd_z = mn * gc * v_r
                    cd_init = True
                cd_z += ac * (mn * a_model + mn * gc * v_r - cd_z)
                cd_d = cd_z - mn * gc * v_r
                cd_dv = cd_dv + ts * cd_d / mn
                cd_dx = cd_dx + ts * cd_dv
            if has_mrob:
                mrob.measure(x_mod)  # the actuation below sets f_prev
                head = _ring(head + 1, hn)
                hx[head] = x_mod
                hv[head] = mrob.v
                hf[head] = -mrob.f_ext_est
            # the prediction x̃_s, ṽ_s, f̃_s
            if smith:
                xn = hx[head]
                vn = hv[head]
                frac = _history_slots(delay, ts, head, hn, &ia, &ib)
                xh = hx[ia] + frac * (hx[ib] - hx[ia])
                vh = hv[ia] + frac * (hv[ib] - hv[ia])
                xp = x_r + xn - xh
                vp = v_r + vn - vh
                if has_mrob:
                    # Smith on the modelled RFOB force: f̃ = f_r + f_mod(t) - f_mod(t - T̂)
                    fpred = f_r + hf[head] - (hf[ia] + frac * (hf[ib] - hf[ia]))
                else:
                    fpred = f_r + _fmod(xp, vp, rxs5, rxs6, rxs7, side) \
                        - _fmod(x_r, v_r, rxs5, rxs6, rxs7, side)
            elif comp == COMP_CDOB:
                xp = x_r + cd_dx
                vp = v_r + cd_dv
                fpred = f_r + _fmod(xp, vp, rxs5, rxs6, rxs7, side) \
                    - _fmod(x_r, v_r, rxs5, rxs6, rxs7, side)
            else:
                xp, vp, fpred = x_r, v_r, f_r
            if arch == ARCH_FOUR_CHANNEL:
                a_m = -0.5 * (kp * (x_m - xp) + kv * (v_m - vp)) \
                    - 0.5 * kf * (fh_m + fpred) / mn
                # the slave model: the slave's law, fed the master's values without delay
                if has_mrob:
                    f_mod = -mrob.f_ext_est
                else:
                    f_mod = _fmod(x_mod, v_mod, rxs5, rxs6, rxs7, side)
                a_model = 0.5 * (kp * (x_m - x_mod) + kv * (v_m - v_mod)) \
                    - 0.5 * kf * (fh_m + f_mod) / mn
            elif arch == ARCH_POSITION_FORCE:
                a_m = -kf * (fh_m + fpred) / mn - mdamp * v_m
                a_model = kp * (x_m - x_mod) + kv * (v_m - v_mod)
            else:
                a_m = kp * (x_m0 - x_m) - kv * v_m
                if t < fr_t0:
                    f_ref = 0.0
                elif fr_ramp <= 0 or t >= fr_t0 + fr_ramp:
                    f_ref = fr_f
                else:
                    f_ref = fr_f * (t - fr_t0) / fr_ramp
                a_model = kf * (f_ref - side * fpred) / mn * side - kd * vp
                u_s_cmd = mn * a_model
            if has_mrob:
                # the nominal slave: u + f_dis applied, the environment model pushing back
                f_app = mn * a_model + mrob.f_dis
                mrob.f_prev = f_app
                v_mod += ts * (f_app - _fmod(x_mod, v_mod, rxs5, rxs6, rxs7, side)) / mn
                x_mod += ts * v_mod
            else:
                v_mod += ts * a_model
                x_mod += ts * v_mod
                if smith and mcorr > 0:
                    # the model T̂ ago should be the slave as received now
                    frac = _history_slots(delay, ts, head, hn, &ia, &ib)
                    xh = hx[ia] + frac * (hx[ib] - hx[ia])
                    vh = hv[ia] + frac * (hv[ib] - hv[ia])
                    g = mcorr * ts
                    x_mod += g * (x_r - xh)
                    v_mod += g * (v_r - vh)
                head = _ring(head + 1, hn)
                hx[head] = x_mod
                hv[head] = v_mod
                hf[head] = 0.0
            u_m = mn * a_m
            fp_[0] = x_m
            fp_[1] = v_m
            fp_[2] = fh_m
            fp_[3] = u_s_cmd
            fp_[4] = t
            fwd_push(k, t, d1[k], fwd_pkt)
            # ---- actuate: u + DOB, the operator's hand on the master
            if op_none:
                xh_op, f_h = NAN, 0.0
            else:
                while op_i < op_n and op_t[op_i] <= t:
                    op_i += 1
                if op_i >= op_n:
                    xh_op, vh_op = op_x[op_n - 1], 0.0
                else:
                    t0, t1, x0, x1 = op_t[op_i - 1], op_t[op_i], op_x[op_i - 1], op_x[op_i]
                    if t1 <= t0:
                        xh_op, vh_op = x1, 0.0
                    else:
                        vh_op = (x1 - x0) / (t1 - t0)
                        xh_op = x0 + vh_op * (t - t0)
                f_h = kh * (xh_op - x_m) + bh * (vh_op - v_m)
            f_m = u_m + (rm.f_dis if rm.dob_enabled else 0.0)
            if not isfinite(f_m):
                f_m = 0.0
            f_m = m_lim if f_m > m_lim else (-m_lim if f_m < -m_lim else f_m)
            rm.f_prev = f_m
            f_s = u_s + (rs.f_dis if rs.dob_enabled else 0.0)
            if not isfinite(f_s):
                f_s = 0.0
            f_s = s_lim if f_s > s_lim else (-s_lim if f_s < -s_lim else f_s)
            rs.f_prev = f_s
            m.drive.command(f_m + f_h)
            s.drive.command(f_s)
            f_env = fb_s.contact_force_N
            rec[k, 0] = t
            rec[k, 1] = xh_op
            rec[k, 2] = f_h
            rec[k, 3] = x_m
            rec[k, 4] = v_m
            rec[k, 5] = x_s
            rec[k, 6] = v_s
            rec[k, 7] = rxm0
            rec[k, 8] = x_r
            rec[k, 9] = xp
            rec[k, 10] = fh_m
            rec[k, 11] = fh_s
            rec[k, 12] = f_r
            rec[k, 13] = fpred
            rec[k, 14] = f_env
            rec[k, 15] = u_m
            rec[k, 16] = u_s
            rec[k, 17] = rtt_true
            rec[k, 18] = raw
            rec[k, 19] = delay
            rec[k, 20] = rxs5
            if env_enabled:
                g = side * (x_s - xe_true)
                rec[k, 21] = g if g > 0.0 else 0.0
            else:
                rec[k, 21] = 0.0
            rec[k, 22] = rxm2
            k += 1
            if not (isfinite(u_m) and isfinite(u_s)):
                outcome, reason = "safety_stop", "non-finite force"
                break
    finally:
        # the state the Python objects keep after the run
        lpf_u.y = lu_y
        lpf_y.y = ly_y
        rls.theta = [th0, th1, th2]
        rls.P = [[P[i][j] for j in range(3)] for i in range(3)]
        rls.samples = rls_n
        hist.x = list(hx)
        hist.v = list(hv)
        hist.f = list(hf)
        hist.head = head
    return outcome, reason, k
