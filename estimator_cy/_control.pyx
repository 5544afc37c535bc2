# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""Per-sample controller math (compiled): robot-side DOB/RFOB, master-side PD, Smith, CDOB.

Discrete first-order low-pass used throughout: y_k = y_{k-1} + a (x_k - y_{k-1}),
a = g Ts / (1 + g Ts), with the cutoff g in rad/s. Units are SI (m, s, N, kg).
"""
from libc.math cimport sin, floor, M_PI, isfinite
from libc.stdint cimport uint64_t
from estimator_cy._rng cimport gauss
import numpy as np

# the controller kinds: the ControllerKind enum of _control.pxd, also as module ints
globals().update({m.name: int(m) for m in ControllerKind})
KINDS = {"none": <int>KIND_NONE, "smith": <int>KIND_SMITH, "cdob": <int>KIND_CDOB,
         "smith_adaptive": <int>KIND_SMITH_ADAPTIVE, "cdob_tv": <int>KIND_CDOB_TV}
#: cdob_tv: corner [rad/s] of the high-pass on the CDOB compensation when none is given
CDOB_TV_CUTOFF_RAD_S = 0.3


cpdef double lpf_coefficient(double cutoff_rad_s, double ts):
    """The low-pass coefficient a = g Ts / (1 + g Ts) for cutoff g [rad/s] and period Ts [s]."""
    return cutoff_rad_s * ts / (1.0 + cutoff_rad_s * ts)


cdef class LowPass:
    """First-order low-pass filter y_k = y_{k-1} + a (x_k - y_{k-1})."""
    cdef public double a, y

    def __init__(self, double cutoff_rad_s, double ts, double y0=0.0):
        self.a = lpf_coefficient(cutoff_rad_s, ts)
        self.y = y0

    cpdef double step(self, double x):
        self.y += self.a * (x - self.y)
        return self.y


cdef class RobotSide:
    """Robot side of the loop: pseudo-derivative velocity, DOB, reaction force observer.

    measure(x [m]) updates v [m/s], the DOB output f_dis [N] and the reaction force estimate
    f_ext_est [N]; actuate(u_d [N]) returns the force to apply, u_d + f_dis, clamped.
    """

    def __init__(self, double ts, double mass_kg, double velocity_cutoff_rad_s,
                 double dob_cutoff_rad_s, bint dob_enabled=True, double rfob_bias_N=0.0,
                 double rfob_ripple_N=0.0, double rfob_ripple_period_m=0.02,
                 double rfob_viscous_Ns_per_m=0.0):
        self.ts = ts
        self.mn = mass_kg
        self.gv = velocity_cutoff_rad_s
        self.gd = dob_cutoff_rad_s
        self.dob_enabled = dob_enabled
        self.rfob_bias = rfob_bias_N
        self.rfob_ripple = rfob_ripple_N
        self.rfob_period = rfob_ripple_period_m
        self.rfob_viscous = rfob_viscous_Ns_per_m
        self.av = lpf_coefficient(velocity_cutoff_rad_s, ts)
        self.ad = lpf_coefficient(dob_cutoff_rad_s, ts)
        self.reset()

    def reset(self):
        self.first = True
        self.gap = 0
        self.x_prev = 0.0
        self.v = 0.0
        self.z = 0.0
        self.f_prev = 0.0
        self.f_dis = 0.0
        self.f_ext_est = 0.0

    cdef void measure(self, double x) noexcept nogil:
        cdef double c = self.mn * self.gd, model
        if self.first:
            # Start the DOB from the identified idle disturbance, so that the motor is not
            # pushed by the magnet bias while the observer converges.
            self.x_prev = x
            self.first = False
            model = self.rfob_bias + self.rfob_ripple * sin(2.0 * M_PI * x / self.rfob_period)
            self.z = -model
            self.f_prev = -model if self.dob_enabled else 0.0
        if self.gap > 0:
            # after missed cycles the difference spans 1 + gap periods: take it as the
            # velocity, and carry the disturbance estimate over the gap (the observer's
            # Mn gd v term would read the velocity change as one period's acceleration)
            self.v = (x - self.x_prev) / (self.ts * (1 + self.gap))
            self.z = self.f_dis + c * self.v
            self.gap = 0
        else:
            self.v += self.av * ((x - self.x_prev) / self.ts - self.v)
        self.x_prev = x
        self.z += self.ad * ((self.f_prev + c * self.v) - self.z)
        # f_dis = LPF(f - Mn a): minus the total disturbance, the force that cancels it.
        self.f_dis = self.z - c * self.v
        model = self.rfob_bias + self.rfob_ripple * sin(2.0 * M_PI * x / self.rfob_period) \
            - self.rfob_viscous * self.v
        self.f_ext_est = -self.f_dis - model

    cdef double actuate(self, double u_d, double force_limit) noexcept nogil:
        cdef double f = u_d
        if self.dob_enabled:
            f += self.f_dis
        if not isfinite(f):
            f = 0.0
        if f > force_limit:
            f = force_limit
        elif f < -force_limit:
            f = -force_limit
        self.f_prev = f
        return f

    def py_step(self, double x, double u_d, double force_limit=1e12):
        """Python entry for tests: measure(x) then actuate(u_d); returns the applied force [N]."""
        self.measure(x)
        return self.actuate(u_d, force_limit)

    def py_measure(self, double x):
        """Python entry (the robot node): measure the sampled position x [m]."""
        self.measure(x)

    def py_actuate(self, double u_d, double force_limit=1e12):
        """Python entry (the robot node): the force [N] to apply for command u_d [N]."""
        return self.actuate(u_d, force_limit)


cdef inline void _model_step(MasterSide m, double up, double ts) noexcept nogil:
    """One period of the nominal model 1/(Mn s^2) under a zero-order hold of ``up``, pushed
    onto the Smith history."""
    m.x_m += m.v_m * ts + 0.5 * up / m.mn * ts * ts
    m.v_m += up / m.mn * ts
    m.head = (m.head + 1) % m.hist_len
    m.hist_x[m.head] = m.x_m
    m.hist_v[m.head] = m.v_m
    if m.count < m.hist_len:
        m.count += 1


cdef inline void _cdob_model_step(MasterSide m, double d, double ts) noexcept nogil:
    """One period of the CDOB's model 1/(Mn s^2) driven by its estimate ``d``."""
    m.x_d += m.v_d * ts + 0.5 * d / m.mn * ts * ts
    m.v_d += d / m.mn * ts


cdef class MasterSide:
    """Master side: PD (acceleration form) on a delay-compensated prediction.

    kind: 0 none (x_pred = x_fb), 1 smith, 2 cdob, 3 smith_adaptive (Smith with the delay passed
    in every step), 4 cdob_tv (the CDOB with its compensation high-passed twice at
    ``drift_cutoff_rad_s``, default CDOB_TV_CUTOFF_RAD_S: the plant position is fed back at DC,
    so a plant/model offset left by a time-varying forward delay does not drift; docs/cdob.md).
    The CDOB and the estimator signals u_f, y_f [N] are computed in every kind.
    The Smith model history is a ring buffer read at an arbitrary past time (linear
    interpolation between samples).

    ``hold_stale_feedback`` (default True): a step whose ``x_fb`` and ``v_fb`` are exactly those
    of the step before is held feedback (no packet arrived; a fresh measurement changes the
    filtered velocity every cycle), not a measurement. The CDOB runs on as before, but ``y_f``,
    the estimator's reconstruction, keeps its last fresh value instead of following the CDOB's
    decay on a frozen velocity (which correlates with any smooth ``u_f`` and gave false peaks
    at short lags after backward loss bursts); ``feedback_stale`` says which steps were held.

    ``handover_s`` > 0: a bumpless switch of ``kind`` between none, smith, cdob and
    smith_adaptive (the self-correcting Smith's safe start and CDOB fallback). At the first step
    under the new kind the difference between the old kind's prediction and the new one's
    (position [m] and velocity [m/s]) becomes an offset added to the prediction, so the
    prediction and u are continuous across the switch; the offset then decays to zero as a
    first-order low-pass with time constant ``handover_s`` [s]. 0: the switch is a step.
    """

    def __init__(self, int kind, double ts, double mass_kg, double kp, double kv,
                 double cdob_cutoff_rad_s, double history_s, double velocity_cutoff_rad_s=1000.0,
                 bint match_velocity_filter=True, double dither_N=0.0,
                 unsigned long long seed=0, double drift_cutoff_rad_s=0.0,
                 bint hold_stale_feedback=True, double handover_s=0.0):
        if not KIND_NONE <= kind <= KIND_CDOB_TV:
            raise ValueError(f"kind must be 0..4, got {kind}")
        self.kind = kind
        self.ts = ts
        self.mn = mass_kg
        self.kp = kp
        self.kv = kv
        self.gc = cdob_cutoff_rad_s
        self.gv = velocity_cutoff_rad_s
        self.match_velocity_filter = match_velocity_filter
        self.ac = lpf_coefficient(cdob_cutoff_rad_s, ts)
        self.av = lpf_coefficient(velocity_cutoff_rad_s, ts)
        self.dither_std = dither_N
        self.hold_stale_feedback = hold_stale_feedback
        self.drift_a = lpf_coefficient(drift_cutoff_rad_s, ts) if drift_cutoff_rad_s > 0 else 0.0
        self.hp_a = lpf_coefficient(drift_cutoff_rad_s if drift_cutoff_rad_s > 0
                                    else CDOB_TV_CUTOFF_RAD_S, ts)
        self.rng = seed * <uint64_t>0x2545F4914F6CDD1D + <uint64_t>0x9E37
        self.ho_a = lpf_coefficient(1.0 / handover_s, ts) if handover_s > 0 else 0.0
        self.hist_len = <Py_ssize_t>(history_s / ts) + 2
        self.hist_x = np.zeros(self.hist_len)
        self.hist_v = np.zeros(self.hist_len)
        self.reset()

    def reset(self):
        self.hist_x[:] = 0.0
        self.hist_v[:] = 0.0
        self.head = 0
        self.count = 1
        self.x_m = 0.0
        self.v_m = 0.0
        self.zc = 0.0
        self.ufp = 0.0
        self.um = 0.0
        self.uf = 0.0
        self.x_d = 0.0
        self.v_d = 0.0
        self.u = 0.0
        self.u_finite = True
        self.u_prev = 0.0
        self.u_prev2 = 0.0
        self.x_pred = 0.0
        self.v_pred = 0.0
        self.d_cdob = 0.0
        self.u_f = 0.0
        self.y_f = 0.0
        self.dither = 0.0
        self.dv_est = 0.0
        self.hx1 = self.hx2 = self.hv1 = self.hv2 = 0.0
        self.feedback_stale = False
        self.fb_seen = False
        self.x_fb_prev = self.v_fb_prev = self.y_f_fresh = 0.0
        self.last_kind = self.kind
        self.ho_x = self.ho_v = 0.0
        self.ho_active = False

    cdef double history_at(self, double delay_samples, bint velocity) noexcept nogil:
        """Model position (or velocity) ``delay_samples`` samples ago, interpolated."""
        cdef double d = delay_samples, frac, a, b
        cdef Py_ssize_t i0, n = self.hist_len, maxd = self.count - 1
        cdef double[::1] h = self.hist_v if velocity else self.hist_x
        if d < 0.0 or not isfinite(d):
            d = 0.0
        if d > maxd:
            d = maxd
        i0 = <Py_ssize_t>floor(d)
        frac = d - i0
        a = h[(self.head - i0 + n) % n]
        if frac == 0.0:
            return a
        b = h[(self.head - i0 - 1 + 2 * n) % n]
        return a + frac * (b - a)

    def model_history(self, double delay_s):
        """Python entry: (x_m, v_m) of the Smith model ``delay_s`` seconds ago."""
        d = delay_s / self.ts
        return self.history_at(d, False), self.history_at(d, True)

    cdef double step(self, double x_fb, double v_fb, double x_ref, double v_ref,
                     double delay_s) noexcept nogil:
        cdef double ts = self.ts, c = self.mn * self.gc, up = self.u_prev, d, um_in
        cdef double dsamp, vm_past, hp
        # Nominal model 1/(Mn s^2), exact under a zero-order hold of u_{k-1}.
        _model_step(self, up, ts)
        # CDOB: d = LPF_gc(u + Mn gc v_fb) - Mn gc v_fb ~ LPF(u(t) - u(t - T)).
        self.zc += self.ac * ((up + c * v_fb) - self.zc)
        d = self.zc - c * v_fb
        self.d_cdob = d
        _cdob_model_step(self, d, ts)
        # Estimator inputs: y_f = LPF_gc(u) - d ~ LPF_gc(u(t - T)); u_f goes through the same
        # chain the feedback went through (half-sample difference quotient, velocity filter).
        self.ufp += self.ac * (up - self.ufp)
        self.y_f = self.ufp - d
        # held feedback is not a measurement: y_f keeps its last fresh value
        self.feedback_stale = self.fb_seen and x_fb == self.x_fb_prev and v_fb == self.v_fb_prev
        self.fb_seen = True
        self.x_fb_prev = x_fb
        self.v_fb_prev = v_fb
        if self.hold_stale_feedback:
            if self.feedback_stale:
                self.y_f = self.y_f_fresh
            else:
                self.y_f_fresh = self.y_f
        if self.match_velocity_filter:
            um_in = 0.5 * (up + self.u_prev2)
            self.um += self.av * (um_in - self.um)
            self.uf += self.ac * (self.um - self.uf)
            self.u_f = self.uf
        else:
            self.u_f = self.ufp
        # Prediction.
        if self.kind == KIND_SMITH or self.kind == KIND_SMITH_ADAPTIVE:
            dsamp = delay_s / ts
            vm_past = self.history_at(dsamp, True)
            self.x_pred = x_fb + self.x_m - self.history_at(dsamp, False)
            self.v_pred = v_fb + self.v_m - vm_past
            if self.drift_a > 0.0:
                # A velocity offset between plant and model (an impulse the model never saw,
                # e.g. a command held over missed cycles) is not corrected by a Smith predictor
                # on an integrating plant: it leaves a position error of offset x delay. The
                # slow estimate of the offset, times the delay, closes that.
                self.dv_est += self.drift_a * ((v_fb - vm_past) - self.dv_est)
                self.x_pred += self.dv_est * delay_s
        elif self.kind == KIND_CDOB:
            self.x_pred = x_fb + self.x_d
            self.v_pred = v_fb + self.v_d
        elif self.kind == KIND_CDOB_TV:
            # The CDOB's prediction is (1 - Q) x_fb + Q x_model at DC: the plant position is
            # not fed back there, and an impulse the model never saw (a time-varying forward
            # delay repeats and drops commands) drifts away. (1 - P)^2, P = LPF_g0, removes
            # the compensation's DC and ramp, so x_pred -> x_fb below g0.
            self.hx1 += self.hp_a * (self.x_d - self.hx1)
            hp = self.x_d - self.hx1
            self.hx2 += self.hp_a * (hp - self.hx2)
            self.x_pred = x_fb + hp - self.hx2
            self.hv1 += self.hp_a * (self.v_d - self.hv1)
            hp = self.v_d - self.hv1
            self.hv2 += self.hp_a * (hp - self.hv2)
            self.v_pred = v_fb + hp - self.hv2
        else:
            self.x_pred = x_fb
            self.v_pred = v_fb
        if self.kind != self.last_kind:
            self._handover(x_fb, v_fb, delay_s)
        if self.ho_active:
            self.x_pred += self.ho_x
            self.v_pred += self.ho_v
            self.ho_x -= self.ho_a * self.ho_x
            self.ho_v -= self.ho_a * self.ho_v
        self.u = self.mn * (self.kp * (x_ref - self.x_pred) + self.kv * (v_ref - self.v_pred))
        if self.dither_std > 0.0:
            # Persistent excitation for the delay estimator: a small seeded white force.
            self.dither = self.dither_std * gauss(&self.rng)
            self.u += self.dither
        # a non-finite output is never applied; u_finite tells the caller it happened
        self.u_finite = isfinite(self.u)
        if not self.u_finite:
            self.u = 0.0
        self.u_prev2 = self.u_prev
        self.u_prev = self.u
        return self.u

    cdef void _handover(self, double x_fb, double v_fb, double delay_s) noexcept nogil:
        """The first step under a new ``kind``: the old kind's prediction minus the new one's
        is added to the offset (both kinds among none, smith, cdob, smith_adaptive, and
        ``handover_s`` > 0; otherwise the switch is a step)."""
        cdef int old = self.last_kind
        cdef double xo, vo, dsamp
        self.last_kind = self.kind
        if self.ho_a <= 0.0 or old == KIND_CDOB_TV or self.kind == KIND_CDOB_TV:
            return
        if old == KIND_SMITH or old == KIND_SMITH_ADAPTIVE:
            dsamp = delay_s / self.ts
            xo = x_fb + self.x_m - self.history_at(dsamp, False)
            vo = v_fb + self.v_m - self.history_at(dsamp, True)
            if self.drift_a > 0.0:
                xo += self.dv_est * delay_s
        elif old == KIND_CDOB:
            xo = x_fb + self.x_d
            vo = v_fb + self.v_d
        else:
            xo = x_fb
            vo = v_fb
        self.ho_x += xo - self.x_pred
        self.ho_v += vo - self.v_pred
        self.ho_active = True

    cdef void hold(self, Py_ssize_t cycles) noexcept nogil:
        """Missed cycles: u was held; advance the models and the history over them."""
        cdef Py_ssize_t _k
        cdef double ts = self.ts, up = self.u_prev, d = self.d_cdob
        for _k in range(cycles):
            _model_step(self, up, ts)
            _cdob_model_step(self, d, ts)
        self.u_prev2 = up

    def py_hold(self, Py_ssize_t cycles):
        self.hold(cycles)

    def py_step(self, double x_fb, double v_fb, double x_ref, double v_ref, double delay_s):
        """Python entry for tests; returns u [N]."""
        return self.step(x_fb, v_fb, x_ref, v_ref, delay_s)


cdef class DelayShaper:
    """Hold and rate-limit a raw delay estimate [s] before it reaches the Smith predictor.

    ``update(raw, accept, age_s)`` per cycle:

    1. Feedback age (``age_window > 0``): ``age_s`` is how long ago [s] the feedback in use
       arrived (0 when a packet arrived this cycle; the master sees this without any echo). The
       effective round trip is the arrival-time round trip plus that age. A raw estimate
       describes the window's mean effective round trip, so the mean age over the last
       ``age_window`` cycles is taken off it, and the current age is added to the output.
    2. When accept and raw is finite, raw (clamped to [lo, hi]) becomes the target; otherwise the
       last target is held. ``value`` moves toward the target by at most ``max_rate_s_per_s * ts``
       per step; the output is ``value`` plus the current age.
    3. ``hold_after_s`` > 0 (default 0.02 s): after more than that long without an accepted
       estimate the target is dropped (set to ``value``): the shaper moves only while its target
       is being confirmed. A false peak accepted for a few cycles and then rejected no longer
       drags the delay toward it at the full rate for as long as the rejection lasts (a real
       change goes on being accepted). 0: the last target is pursued indefinitely.

    ``confidence`` [0, 1]: the share of recent cycles with an accepted estimate, an exponential
    average with time constant ``confidence_tau_s`` (1 after a long run of accepted estimates,
    0 after a long run without). ``value`` is the shaped arrival-time round trip, ``output``
    what the last update returned.
    """

    def __init__(self, double initial_s, double max_rate_s_per_s, double ts, double lo=0.0,
                 double hi=1e9, Py_ssize_t age_window=0, double confidence_tau_s=0.2,
                 double initial_confidence=1.0, double hold_after_s=0.02):
        self.value = initial_s
        self.target = initial_s
        self.output = initial_s
        self.ts = ts
        self.max_step = max_rate_s_per_s * ts
        self.lo = lo
        self.hi = hi
        self.age_window = age_window if age_window > 0 else 0
        self.age_ring = np.zeros(max(age_window, 1))
        self.conf_a = ts / confidence_tau_s if confidence_tau_s > ts else 1.0
        self.initial_confidence = initial_confidence
        self.hold_after = <Py_ssize_t>(hold_after_s / ts + 0.5) if hold_after_s > 0 else 0
        self.reset()

    def reset(self):
        """Forget the ages and the confidence (value and target are kept)."""
        self.idle = 0
        self.age_head = 0
        self.age_sum = 0.0
        self.age_ring[:] = 0.0
        self.confidence = self.initial_confidence

    cdef double update(self, double raw, bint accept, double age_s=0.0) noexcept nogil:
        cdef double step, mean_age = 0.0
        cdef bint ok = accept and isfinite(raw)
        if self.age_window > 0:
            if not (age_s >= 0.0):
                age_s = 0.0
            self.age_sum += age_s - self.age_ring[self.age_head]
            self.age_ring[self.age_head] = age_s
            self.age_head = (self.age_head + 1) % self.age_window
            mean_age = self.age_sum / self.age_window
        else:
            age_s = 0.0
        if ok:
            raw -= mean_age
            if raw < self.lo:
                raw = self.lo
            if raw > self.hi:
                raw = self.hi
            self.target = raw
        self.confidence += self.conf_a * ((1.0 if ok else 0.0) - self.confidence)
        if ok:
            self.idle = 0
        else:
            self.idle += 1
            if self.hold_after > 0 and self.idle > self.hold_after:
                self.target = self.value
        step = self.target - self.value
        if step > self.max_step:
            step = self.max_step
        elif step < -self.max_step:
            step = -self.max_step
        self.value += step
        self.output = self.value + age_s
        return self.output

    def py_update(self, double raw, bint accept=True, double age_s=0.0):
        """Python entry: one update; returns the delay for the Smith predictor [s]."""
        return self.update(raw, accept, age_s)

    def update_many(self, raw, accept=None, age_s=None):
        """Feed arrays (accept: all True, age: 0 when not given); per-sample outputs [s]."""
        r = np.ascontiguousarray(raw, dtype=np.float64)
        n = r.shape[0]
        acc = np.ones(n, dtype=np.uint8) if accept is None else \
            np.ascontiguousarray(accept, dtype=np.uint8)
        ages = np.zeros(n) if age_s is None else np.ascontiguousarray(age_s, dtype=np.float64)
        if acc.shape[0] != n or ages.shape[0] != n:
            raise ValueError("raw, accept and age_s must have the same length")
        out = np.empty(n)
        cdef const double[::1] rv = r
        cdef const unsigned char[::1] av = acc
        cdef const double[::1] gv = ages
        cdef double[::1] ov = out
        cdef Py_ssize_t i, m = n
        with nogil:
            for i in range(m):
                ov[i] = self.update(rv[i], av[i] != 0, gv[i])
        return out
