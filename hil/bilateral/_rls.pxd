# Environment identification on the slave: recursive least squares with forgetting on
# f = Ke (x - x_e) + Be v, theta = [Ke, Be, -Ke x_e], regressor [x, v, 1] (docs/bilateral.md
# "Environment model"). hil.bilateral.EnvironmentRLS is the same arithmetic in Python.

cdef enum:
    RLS_MIN_SAMPLES = 50  # contact samples before the estimate replaces the prior


cdef struct Rls:
    double th0, th1, th2  # theta
    double P[3][3]  # covariance
    double lam  # forgetting factor
    long n  # contact samples seen
    double pr_ke, pr_be, pr_xe  # the prior: Ke [N/m], Be [N s/m], x_e [m]


cdef inline void rls_update(Rls* r, double x, double v, double f) noexcept nogil:
    """One sample: position x [m], velocity v [m/s], force f [N] (+ into the wall)."""
    cdef double lam = r.lam
    cdef double pp0 = r.P[0][0] * x + r.P[0][1] * v + r.P[0][2]
    cdef double pp1 = r.P[1][0] * x + r.P[1][1] * v + r.P[1][2]
    cdef double pp2 = r.P[2][0] * x + r.P[2][1] * v + r.P[2][2]
    cdef double den = lam + x * pp0 + v * pp1 + pp2
    cdef double g0 = pp0 / den, g1 = pp1 / den, g2 = pp2 / den
    cdef double err = f - (r.th0 * x + r.th1 * v + r.th2)
    r.th0 = r.th0 + g0 * err
    r.th1 = r.th1 + g1 * err
    r.th2 = r.th2 + g2 * err
    # P is symmetric: phi^T P = Pphi^T
    r.P[0][0] = (r.P[0][0] - g0 * pp0) / lam
    r.P[0][1] = (r.P[0][1] - g0 * pp1) / lam
    r.P[0][2] = (r.P[0][2] - g0 * pp2) / lam
    r.P[1][0] = (r.P[1][0] - g1 * pp0) / lam
    r.P[1][1] = (r.P[1][1] - g1 * pp1) / lam
    r.P[1][2] = (r.P[1][2] - g1 * pp2) / lam
    r.P[2][0] = (r.P[2][0] - g2 * pp0) / lam
    r.P[2][1] = (r.P[2][1] - g2 * pp1) / lam
    r.P[2][2] = (r.P[2][2] - g2 * pp2) / lam
    r.n += 1


cdef inline void rls_params(const Rls* r, double* ke, double* be, double* xe) noexcept nogil:
    """Ke [N/m], Be [N s/m] (>= 0), x_e [m]: the prior until RLS_MIN_SAMPLES give Ke > 1."""
    if r.n < RLS_MIN_SAMPLES or not r.th0 > 1.0:
        ke[0], be[0], xe[0] = r.pr_ke, r.pr_be, r.pr_xe
    else:
        ke[0] = r.th0
        be[0] = 0.0 if 0.0 > r.th1 else r.th1
        xe[0] = -r.th2 / r.th0
