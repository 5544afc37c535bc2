# Time-domain passivity (Hannaford & Ryu, IEEE T-RO 18(1), 2002; Ryu, Kwon, Hannaford, IEEE
# T-CST 12(2), 2004) on a time-delay power network (Artigas, Ryu, Preusche et al.): each port
# of the network (the controllers and the channel between the two motors) splits its power
# into input and output energy; each side sends its input energy in its packets; the
# passivity observer on one side is W = E_in(other side, as received) - E_out(this side), and
# an impedance-type passivity controller (a variable damper on the port force) keeps W >= 0.
# Port power: P = F v [W], F the force the network applies to the axis [N] (+ along +x), v
# the axis velocity [m/s]; P > 0 is output. docs/bilateral.md "Time-domain passivity".


cdef struct TdpaPort:
    double e_in  # input energy of this port so far [J]
    double e_out  # output energy of this port so far [J]
    double e_peer  # the other port's input energy, as received [J]
    double alpha  # the damper of the last correction [N s/m] (0: none)
    double e_pc  # energy the controller took out so far [J]


cdef inline double tdpa_control(TdpaPort* p, double f, double v, double ts) noexcept nogil:
    """The port force [N] to apply instead of ``f`` at velocity ``v``: ``f`` itself while the
    output energy stays within the input energy received, else ``f - alpha v`` with the
    damper alpha >= 0 that spends exactly what is left (|result| <= |f|, never a larger
    force)."""
    cdef double budget = p.e_peer - p.e_out, out = f * v * ts, g
    p.alpha = 0.0
    if out <= 0.0 or out <= budget:
        return f  # input, or output within the budget
    if budget < 0.0:
        budget = 0.0
    g = budget / (ts * v)
    p.alpha = (f - g) / v
    p.e_pc += out - budget
    return g


cdef inline void tdpa_observe(TdpaPort* p, double f, double v, double ts) noexcept nogil:
    """The passivity observer: the power of the force applied ``f`` [N] at ``v`` [m/s] over
    one period into the port's input or output energy."""
    cdef double e = f * v * ts
    if e > 0.0:
        p.e_out += e
    else:
        p.e_in -= e
