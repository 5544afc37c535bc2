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


# The energy reservoir around the predicted channel (smith_tdpa): each side's port draws its
# output from a local pool that its own input fills; what the pool holds above a reserve is
# credited to the other side (the cumulative credit travels in the packets, the other side adds
# what arrives to its pool). The network's energy E_in(m) + E_in(s) - E_out(m) - E_out(s) is
# then the two pools plus the credit in flight, never below zero at any delay. The reserve is
# one round trip of the port's power (T̂ times its average |P| over T̂): a Smith predictor acts
# a round trip before the other side's energy can arrive, so each side keeps what it will
# spend in that time. docs/bilateral.md "smith_tdpa".


cdef struct EnergyPool:
    double pool  # energy available to this port's output [J]
    double sent  # credit sent to the other side so far [J]
    double got  # the other side's credit received so far [J]
    double e_in, e_out  # this port's input and output energy so far [J]
    double e_pc  # energy the controller took out so far [J]
    double power  # average |P| [W]


cdef inline void pool_receive(EnergyPool* p, double credit) noexcept nogil:
    """The other side's cumulative credit ``credit`` [J] as received: what is new joins the
    pool."""
    if credit > p.got:
        p.pool += credit - p.got
        p.got = credit


cdef inline double pool_control(EnergyPool* p, double f, double v, double ts) noexcept nogil:
    """The port force [N] to apply instead of ``f``: ``f`` while its output fits the pool,
    else the damped force that spends the pool exactly (|result| <= |f|)."""
    cdef double out = f * v * ts, budget = p.pool
    if out <= 0.0 or out <= budget:
        return f
    if budget < 0.0:
        budget = 0.0
    p.e_pc += out - budget
    return budget / (ts * v)


cdef inline void pool_observe(EnergyPool* p, double f, double v, double ts, double delay,
                              ) noexcept nogil:
    """The force applied ``f`` [N] at ``v`` [m/s] over one period into the port's energies
    and its pool; the pool above the reserve (``delay`` [s] times the average |P|, averaged
    over ``delay``) credited to the other side."""
    cdef double e = f * v * ts, reserve, a
    if e > 0.0:
        p.e_out += e
        p.pool -= e
    else:
        p.e_in -= e
        p.pool -= e
    a = ts / (delay + ts) if delay > 0.0 else 1.0
    p.power += a * ((e if e > 0.0 else -e) / ts - p.power)
    reserve = delay * p.power if delay > 0.0 else 0.0
    if p.pool > reserve:
        p.sent += p.pool - reserve
        p.pool = reserve
