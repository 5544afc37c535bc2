# Wave variables (Niemeyer & Slotine, IJRR 23(9), 2004; Anderson & Spong, IEEE TAC 34(5),
# 1989) with wave impedance b [N s/m]: u = (F + b xd) / sqrt(2b) forward, w = (F - b xd) /
# sqrt(2b) back, so the port power is F xd = (u^2 - w^2) / 2 and the channel stores the
# energy of the waves in flight. A time-varying delay repeats or drops samples; the receiver
# rescales the wave by sqrt(1 - dT/dt) (Chopra, Spong, Lozano), dT/dt from the packets'
# send stamps (1 - dT/dt = d(stamp)/dt: the receiver's clock and the sender's need no common
# origin), and never delivers more energy than the sender has put in (the cumulative energy
# travels in the packet): the channel's energy E_sent - E_delivered >= 0 in each direction,
# at any delay. docs/bilateral.md "Wave variables".
from libc.math cimport isfinite, sqrt


cdef struct WaveRx:
    # one receiving end of the channel
    double stamp  # send stamp [s] of the packet in use last cycle (nan: none yet)
    double rate  # low-passed d(stamp)/dt = 1 - dT/dt
    double rate_a  # its low-pass coefficient
    double e_out  # energy delivered so far [J]


cdef inline double wave_receive(WaveRx* r, double wave, double stamp, double e_sent,
                                double ts) noexcept nogil:
    """The wave to use this cycle [sqrt(W)]: the received ``wave`` (sent at ``stamp`` [s],
    the sender's cumulative energy ``e_sent`` [J] up to it) rescaled by sqrt(1 - dT/dt) and
    capped so that the energy delivered never exceeds the energy sent; 0 before the first
    packet."""
    cdef double d, e, out
    if not (isfinite(stamp) and isfinite(wave) and isfinite(e_sent)):
        return 0.0
    d = (stamp - r.stamp) / ts if isfinite(r.stamp) else 1.0
    r.stamp = stamp
    r.rate += r.rate_a * (d - r.rate)
    out = wave * sqrt(r.rate) if r.rate > 0.0 else 0.0
    e = 0.5 * out * out * ts
    if r.e_out + e > e_sent:
        # the energy bound: what is left of the energy sent, no more
        e = e_sent - r.e_out
        if not e > 0.0:
            e = 0.0
        out = sqrt(2.0 * e / ts) if out > 0.0 else -sqrt(2.0 * e / ts)
    r.e_out += e
    return out


cdef inline double wave_slave_velocity(double u, double b, double ks, double bs,
                                       double x_sd, double x_s, double v_s) noexcept nogil:
    """The slave port's velocity xd_sd [m/s] from the received wave u: the port is the slave's
    PD controller F_s = Ks (x_sd - x_s) + Bs (xd_sd - v_s) (an impedance, not a position
    source), and u = (F_s + b xd_sd) / sqrt(2b) solved for xd_sd."""
    return (sqrt(2.0 * b) * u - ks * (x_sd - x_s) + bs * v_s) / (b + bs)
