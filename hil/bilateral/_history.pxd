# The Smith predictor's history of the slave model: rings of x [m], v [m/s], f [N], read at an
# arbitrary past delay with linear interpolation (hil.bilateral.History in Python).
from libc.math cimport isfinite


cdef struct Ring:
    double* x
    double* v
    double* f
    Py_ssize_t n, head


cdef inline Py_ssize_t ring_index(Py_ssize_t i, Py_ssize_t n) noexcept nogil:
    """i modulo n, non-negative."""
    i = i % n
    return i + n if i < 0 else i


cdef inline void ring_push(Ring* h, double x, double v, double f) noexcept nogil:
    h.head = ring_index(h.head + 1, h.n)
    h.x[h.head] = x
    h.v[h.head] = v
    h.f[h.head] = f


cdef inline double ring_slots(const Ring* h, double delay, double ts, Py_ssize_t* ia,
                              Py_ssize_t* ib) noexcept nogil:
    """The two slots around ``delay`` [s] back from the newest (``ia`` the newer, ``ib`` the
    older) and the weight of the older one. The lag delay / ts is clamped to [0, n - 2]; a
    non-finite delay reads the newest sample."""
    cdef double d = delay / ts
    cdef Py_ssize_t i
    if not isfinite(d):
        d = 0.0
    if 0.0 > d:
        d = 0.0
    if h.n - 2.0 < d:
        d = h.n - 2.0
    i = <Py_ssize_t>d
    ia[0] = ring_index(h.head - i, h.n)
    ib[0] = ring_index(h.head - i - 1, h.n)
    return d - i


cdef inline double lerp(const double* a, Py_ssize_t ia, Py_ssize_t ib,
                        double frac) noexcept nogil:
    return a[ia] + frac * (a[ib] - a[ia])
