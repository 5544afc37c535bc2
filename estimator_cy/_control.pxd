# Per-sample controller kernels, shared with hil._cycle by cimport.
from libc.stdint cimport uint64_t

cpdef enum ControllerKind:
    # MasterSide.kind; hil.session maps the config's names through KINDS
    KIND_NONE = 0
    KIND_SMITH = 1
    KIND_CDOB = 2
    KIND_SMITH_ADAPTIVE = 3
    KIND_CDOB_TV = 4

cdef class RobotSide:
    cdef public double ts, mn, gv, gd
    cdef public bint dob_enabled
    cdef public double rfob_bias, rfob_ripple, rfob_period, rfob_viscous
    cdef public double av, ad
    cdef public double x_prev, v, z, f_prev, f_dis, f_ext_est
    cdef bint first
    cdef public int gap
    cdef void measure(self, double x) noexcept nogil
    cdef double actuate(self, double u_d, double force_limit) noexcept nogil


cdef class MasterSide:
    cdef public int kind
    cdef public double ts, mn, kp, kv, gc, gv
    cdef public bint match_velocity_filter
    cdef public double ac, av
    cdef double[::1] hist_x
    cdef double[::1] hist_v
    cdef Py_ssize_t hist_len, head, count
    cdef public double x_m, v_m, zc, ufp, um, uf, x_d, v_d
    cdef public double u, u_prev, u_prev2
    cdef public double x_pred, v_pred, d_cdob, u_f, y_f
    cdef public double dither_std, dither
    cdef uint64_t rng  # the state of estimator_cy._rng's splitmix64, as it declares it
    cdef public double drift_a, dv_est
    cdef public double hp_a, hx1, hx2, hv1, hv2
    cdef public bint u_finite
    cdef public bint hold_stale_feedback, feedback_stale
    cdef bint fb_seen
    cdef double x_fb_prev, v_fb_prev, y_f_fresh
    cdef public double ho_a, ho_x, ho_v
    cdef public int last_kind
    cdef public bint ho_active
    cdef double history_at(self, double delay_samples, bint velocity) noexcept nogil
    cdef double step(self, double x_fb, double v_fb, double x_ref, double v_ref,
                     double delay_s) noexcept nogil
    cdef void _handover(self, double x_fb, double v_fb, double delay_s) noexcept nogil
    cdef void hold(self, Py_ssize_t cycles) noexcept nogil


cdef class DelayShaper:
    cdef public double value, target, output, ts, max_step, lo, hi
    cdef public Py_ssize_t age_window, age_head
    cdef double[::1] age_ring
    cdef public double age_sum, conf_a, initial_confidence, confidence
    cdef public Py_ssize_t hold_after, idle
    cdef double update(self, double raw, bint accept, double age_s=*) noexcept nogil
