# Bilateral CDOB (Natori, Tsuji, Ohnishi, Hace, Jezernik, IEEE TIE 57(3), 2010): the network
# disturbance d = Mn (a_mod - a_s^r) estimated without a delay model,
# d = LPF_gc(Mn a_mod + Mn gc v_r) - Mn gc v_r, then Δv = ∫ d / Mn, Δx = ∫ Δv.


cdef struct Cdob:
    double z  # the low-pass state [N]
    double dx, dv  # the corrections [m], [m/s]
    double a  # the low-pass coefficient at gc
    double gc  # cut-off [rad/s]
    double mn  # nominal mass [kg]
    bint init


cdef inline void cdob_step(Cdob* c, double a_model, double v_r, double ts) noexcept nogil:
    """One period: the model's acceleration a_model [m/s^2] (last cycle's), the slave's
    velocity as received v_r [m/s]."""
    cdef double d
    if not c.init:
        c.z = c.mn * c.gc * v_r
        c.init = True
    c.z += c.a * (c.mn * a_model + c.mn * c.gc * v_r - c.z)
    d = c.z - c.mn * c.gc * v_r
    c.dv = c.dv + ts * d / c.mn
    c.dx = c.dx + ts * c.dv


cdef struct HighPass2:
    # (1 - P)^2 with P = LPF_g0: removes a signal's DC and ramp below g0
    double a  # the low-pass coefficient at g0
    double s1, s2  # the two low-pass states


cdef inline double highpass2(HighPass2* h, double x) noexcept nogil:
    """One sample of x through (1 - P)^2."""
    cdef double hp
    h.s1 += h.a * (x - h.s1)
    hp = x - h.s1
    h.s2 += h.a * (hp - h.s2)
    return hp - h.s2
