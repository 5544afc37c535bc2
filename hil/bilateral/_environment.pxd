# The environment model the master predicts with: a spring-damper wall on one side.


cdef inline double env_force(double x, double v, double ke, double be, double xe,
                             double side) noexcept nogil:
    """The model's reaction force [N] at x [m], v [m/s]: side (Ke pen + Be side v) while
    pen = side (x - xe) > 0, else 0; 0 without a model (Ke <= 0)."""
    cdef double pen
    if not ke > 0.0:
        return 0.0
    pen = side * (x - xe)
    if pen > 0.0:
        return side * (ke * pen + be * side * v)
    return 0.0
