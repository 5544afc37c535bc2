# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The bilateral loop's cycles, compiled, as named stages (docs/bilateral.md).

:func:`run_cycles` runs :meth:`hil.bilateral.BilateralLoop.run` cycle by cycle. Each cycle:

1. **sense** (Python): both drives' ``sample()``; non-finite positions and the soft limits
   stop the run;
2. :meth:`_Core._measure`: each axis's DOB/RFOB (velocity, reaction force ``f̂ = -f_ext_est``);
3. :meth:`_Core._slave`: the slave side: the master's packet as received, the architecture's
   slave law (or the wave port, :meth:`_Core._wave_slave`), the passivity controller on the
   slave's port (``tdpa``, the safe start, ``smith_tdpa``'s pool), the environment RLS (gated
   and reset by the safe start), the backward packet;
4. :meth:`_Core._master_rx`, :meth:`_Core._echo_signals`, the delay estimator (Python) and
   :meth:`_Core._delay` (with the safe start's :meth:`_Core._mode`): the slave's packet as
   received, the echo, the delay the Smith predictor uses;
5. :meth:`_Core._compensate`: the compensation's prediction of the slave (``x̃_s, ṽ_s,
   f̃_s``): one small kernel per method (``_cdob.pxd``, ``_history.pxd``, ``_environment.pxd``;
   the safe start's :meth:`_Core._blend`);
6. :meth:`_Core._master`: the architecture's master law (or the wave's master end) and the
   slave model's own law (``a_model``), the slave model advanced; the passivity controller on
   the master's port; the forward packet;
7. :meth:`_Core._actuate`: the operator's hand, each axis's force (``u + f_dis``, clamped; the
   wave: the port force and the bias cancelled), the passivity observers on the forces
   applied; then both drives' ``command()`` (Python);
8. :meth:`_Core._record`: one row of ``loop.rec`` (``hil.bilateral.COLUMNS``); the passivity
   methods' energies in ``loop.energy`` (``hil.bilateral.ENERGY_COLUMNS``).

:class:`SplitStages` runs one side's stages of the same cycle on a node of a loop split over a
real link (the robot node: 2, 3 and the slave's half of 7; the master node: the master's half of
2, 4 to 6, the master's half of 7 and 8), the packets crossing the transport instead of the
delay lines.

The methods' kernels (``_wave.pxd``, ``_tdpa.pxd``, ``_cdob.pxd``, ``_rls.pxd``, ...) are
inline functions over small structs, each readable alone (docs/bilateral.md, a section each).

The drives, the link (``DelayLine.py_push``/``py_receive``) and the delay estimator
(``update``) are called through their Python APIs; everything else runs without the GIL on the
state of one :class:`_Core` (the cycle's values in one :c:type:`CycleVars`). Units are SI
throughout ([m], [m/s], [N], [s]).
"""
from libc.math cimport NAN, fabs, isfinite, sqrt

import numpy as np

from estimator_cy._control cimport DelayShaper, RobotSide
from hil.bilateral._cdob cimport Cdob, HighPass2, cdob_step, highpass2
from hil.bilateral._environment cimport env_force
from hil.bilateral._history cimport Ring, lerp, ring_push, ring_slots
from hil.bilateral._rls cimport Rls, rls_params, rls_update
from hil.bilateral._tdpa cimport (EnergyPool, TdpaPort, pool_control, pool_observe,
                                  pool_receive, tdpa_control, tdpa_observe)
from hil.bilateral._wave cimport WaveRx, wave_receive, wave_slave_velocity

# architectures and compensations (the config's names, mapped by hil.bilateral)
cdef enum Architecture:
    ARCH_FOUR_CHANNEL = 0
    ARCH_POSITION_FORCE = 1
    ARCH_FORCE = 2

cdef enum Compensation:
    COMP_NONE = 0
    COMP_CDOB = 1
    COMP_SMITH = 2
    COMP_SMITH_ADAPTIVE = 3
    COMP_CDOB_TV = 4
    COMP_SMITH_ECHO = 5
    COMP_WAVE = 6
    COMP_TDPA = 7
    COMP_SMITH_TDPA = 8

cdef enum DelaySource:
    SRC_CORRELATION, SRC_ECHO, SRC_FUSED

ARCH_CODES = {"four_channel": ARCH_FOUR_CHANNEL, "position_force": ARCH_POSITION_FORCE,
              "force": ARCH_FORCE}
COMP_CODES = {"none": COMP_NONE, "cdob": COMP_CDOB, "smith": COMP_SMITH,
              "smith_adaptive": COMP_SMITH_ADAPTIVE, "cdob_tv": COMP_CDOB_TV,
              "smith_echo": COMP_SMITH_ECHO, "wave": COMP_WAVE, "tdpa": COMP_TDPA,
              "smith_tdpa": COMP_SMITH_TDPA}
DELAY_SOURCES = {"correlation": SRC_CORRELATION, "echo": SRC_ECHO, "fused": SRC_FUSED}

# the packets (hil.bilateral.FWD_WIDTH, BWD_WIDTH): forward x_m, v_m, f̂_m, u_s (force
# control), send time, wave u, energy (wave: u-energy sent so far; TDPA: the master port's
# input energy; smith_tdpa: the credit sent so far), delay valid (0/1: the RLS may learn), RLS
# reset count, passive (0/1: the safe start's passivity controller on), the delay in use [s]
cdef enum:
    F_X, F_V, F_F, F_U, F_T, F_WAVE, F_ENERGY, F_VALID, F_RESET, F_PASSIVE, F_DELAY, FWD_N
# backward x_s, v_s, f̂_s, echoed signal, echoed send time, Ke, Be, x_e, wave w, energy (as
# forward), the slave's send time
cdef enum:
    B_X, B_V, B_F, B_ECHO, B_T, B_KE, B_BE, B_XE, B_WAVE, B_ENERGY, B_STAMP, BWD_N

# columns of loop.energy (hil.bilateral.ENERGY_COLUMNS)
cdef enum:
    EW_U_SENT, EW_U_OUT, EW_W_SENT, EW_W_OUT, EW_F_M, EW_F_S, EW_XD_SD
cdef enum:
    ET_IN_M, ET_OUT_M, ET_IN_S, ET_OUT_S, ET_PEER_M, ET_PEER_S, ET_F_M, ET_F_S, ET_PC_M,
    ET_PC_S, ET_PASSIVE, ET_PASSIVE_S
cdef enum:
    EP_IN_M, EP_OUT_M, EP_IN_S, EP_OUT_S, EP_POOL_M, EP_POOL_S, EP_F_M, EP_F_S, EP_SENT_M,
    EP_SENT_S, EP_GOT_M, EP_GOT_S, EP_PASSIVE, ENERGY_N

# columns of a recorded row (hil.bilateral.COLUMNS)
cdef enum:
    R_T, R_XH, R_FH, R_XM, R_VM, R_XS, R_VS, R_XMRX, R_XSRX, R_XSPRED, R_FHM, R_FHS, R_FHSRX,
    R_FHSPRED, R_FENV, R_UM, R_US, R_RTT, R_RTTEST, R_DELAY, R_KEHAT, R_PEN, R_FHMRX, REC_WIDTH


cdef inline double _clamped(double f, double lim) noexcept nogil:
    """f [N], non-finite to 0, clamped to [-lim, lim]."""
    if not isfinite(f):
        f = 0.0
    return lim if f > lim else (-lim if f < -lim else f)


cdef struct CycleVars:
    # what one cycle's stages hand each other
    Py_ssize_t k
    double t
    double x_m, x_s, v_m, v_s, fh_m, fh_s  # measured; f̂ the RFOB reaction forces [N]
    double u_s  # the slave's controller force [N]
    double x_r, v_r, f_r, rtt_true  # the slave as the master received it; the round trip
    double uf, yf, raw  # the estimator's inputs and its raw estimate [s] (nan: none)
    bint accept  # the delay source's value is accepted this cycle
    double xp, vp, fpred  # the compensation's x̃_s, ṽ_s, f̃_s
    double a_m, u_m  # the master's acceleration reference [m/s^2] and force [N]
    double xh_op, f_h  # the operator's intention [m] and hand force [N]
    double f_m, f_s  # the forces commanded (u + f_dis, clamped) [N]
    double f_pm, f_ps  # the port forces the passivity observers see [N]


cdef class _Core:
    """The loop's state between cycles: gains, the kernels' state, what each side last
    received; the stages are its nogil methods."""
    # configuration
    cdef int arch, comp, delay_source
    cdef double ts, mn, kp, kv, kf, mdamp, kd, mcorr, thr, side, x_m0, max_jump
    cdef double fused_age, m_lim, s_lim
    cdef bint adaptive, smith, env_enabled
    # the passivity methods and the safe start
    cdef bint wave, tdpa, safe, pc_on, pc_s, passive, rls_gate, in_transient, delay_valid
    cdef double fallback_conf, reset_rel, reset_count, reset_seen, evidence, evidence_a
    cdef double blend  # the safe start's share of the prediction in use (0 passive, 1 Smith)
    cdef WaveRx wrx_s, wrx_m
    cdef double wb, wsb, wks, wbs, x_sd, xd_sd, e_u_sent, e_w_sent, w_drift, f_port_m
    cdef TdpaPort pm, ps
    cdef bint pool_mode
    cdef EnergyPool qm, qs
    cdef double[:, ::1] energy
    cdef bint record_energy
    cdef HighPass2 hp_x, hp_v
    # per cycle, from the loop: the true surface position [m], the force reference [N], the
    # slave's force-sensor noise [N]
    cdef double[::1] xe_true, f_refs, fs_noise
    cdef bint fs_noisy
    # the operator: (t, x) points from (0, x_m0), a cursor instead of a bisection (t rises)
    cdef bint op_none
    cdef double[::1] op_t, op_x
    cdef Py_ssize_t op_n, op_i
    cdef double kh, bh
    # the axes' DOB/RFOB, the slave model's, the delay shaper
    cdef RobotSide rm, rs, mrob
    cdef bint has_mrob
    cdef DelayShaper shaper
    # the estimator's input filters (LowPass a, y)
    cdef double lu_a, lu_y, ly_a, ly_y
    # the kernels
    cdef Rls rls
    cdef Ring hist
    cdef double[::1] hx, hv, hf
    cdef Cdob cdob
    # the slave model (x_mod, v_mod) and its acceleration, the delay in use
    cdef double x_mod, v_mod, a_model, delay, last_raw, u_s_cmd, t_rx
    cdef bint have_first
    # what each side last received, the packets being sent
    cdef double rxm[FWD_N]
    cdef double rxs[BWD_N]
    cdef double[::1] fwd_pkt, bwd_pkt
    cdef double[:, ::1] rec

    def __init__(self, loop):
        c, cfg = loop.c, loop.cfg
        m, s = loop.m, loop.s
        cdef Py_ssize_t i, j
        self.ts = loop.ts
        self.mn = loop.mn
        self.arch = ARCH_CODES[c.architecture]
        self.comp = COMP_CODES[c.compensation]
        self.delay_source = DELAY_SOURCES[c.delay_source]
        self.kp, self.kv, self.kf = c.kp, c.kv, c.kf
        self.adaptive = self.comp in (COMP_SMITH_ADAPTIVE, COMP_SMITH_ECHO, COMP_SMITH_TDPA)
        self.smith = self.comp == COMP_SMITH or self.adaptive
        if self.comp == COMP_SMITH_ECHO:
            self.delay_source = SRC_ECHO
        # the passivity methods; the safe start (the self-correcting Smith passive until its
        # first valid delay, the RLS gated, reset after a wrong-delay transient, the fallback)
        self.wave = self.comp == COMP_WAVE
        self.tdpa = self.comp in (COMP_TDPA, COMP_SMITH_TDPA) or (
            self.comp == COMP_SMITH_ADAPTIVE and loop.safe_start)
        self.safe = self.comp == COMP_SMITH_TDPA or (
            self.adaptive and loop.safe_start)
        self.rls_gate = self.safe
        self.passive = self.safe  # until the first valid delay
        self.pc_on = self.comp in (COMP_TDPA, COMP_SMITH_TDPA) or self.passive
        self.fallback_conf = c.fallback_confidence
        self.reset_rel = c.rls_reset_delay_change
        self.in_transient = False
        self.blend = 0.0 if self.safe else 1.0
        self.pc_s = self.pc_on
        self.evidence = 1.0
        self.evidence_a = loop.ts / 0.2  # the shaper's confidence time constant, 0.2 s
        self.delay_valid = not self.safe
        self.reset_count = self.reset_seen = 0.0
        self.wb = c.wave_impedance_Ns_per_m if c.wave_impedance_Ns_per_m > 0 else \
            loop.mn * c.kv
        self.wsb = sqrt(2.0 * self.wb)
        self.wks, self.wbs = loop.mn * c.kp, loop.mn * c.kv
        self.w_drift = c.wave_drift_correction_rad_s
        a = c.wave_rate_cutoff_rad_s * loop.ts / (1.0 + c.wave_rate_cutoff_rad_s * loop.ts)
        self.wrx_s = WaveRx(stamp=NAN, rate=1.0, rate_a=a, e_out=0.0)
        self.wrx_m = WaveRx(stamp=NAN, rate=1.0, rate_a=a, e_out=0.0)
        self.x_sd, self.xd_sd, self.e_u_sent, self.e_w_sent = loop.x_s0, 0.0, 0.0, 0.0
        self.f_port_m = 0.0
        self.pm = TdpaPort(e_in=0.0, e_out=0.0, e_peer=0.0, alpha=0.0, e_pc=0.0)
        self.ps = TdpaPort(e_in=0.0, e_out=0.0, e_peer=0.0, alpha=0.0, e_pc=0.0)
        self.pool_mode = self.comp == COMP_SMITH_TDPA
        self.qm = EnergyPool(pool=0.0, sent=0.0, got=0.0, e_in=0.0, e_out=0.0, e_pc=0.0,
                             power=0.0)
        self.qs = EnergyPool(pool=0.0, sent=0.0, got=0.0, e_in=0.0, e_out=0.0, e_pc=0.0,
                             power=0.0)
        a = c.cdob_tv_cutoff_rad_s * loop.ts / (1.0 + c.cdob_tv_cutoff_rad_s * loop.ts)
        self.hp_x = HighPass2(a=a, s1=0.0, s2=0.0)
        self.hp_v = HighPass2(a=a, s1=0.0, s2=0.0)
        self.energy = loop.energy
        self.record_energy = self.energy.shape[0] >= loop.n and loop.n > 0
        if self.record_energy and self.energy.shape[1] < ENERGY_N:
            raise ValueError(f"loop.energy has {self.energy.shape[1]} columns: the loop "
                             f"writes {ENERGY_N}")
        self.fused_age = c.fused_max_age_s
        self.t_rx = NAN
        self.thr = c.contact_threshold_N
        self.side = cfg.environment.side
        self.xe_true = loop.xe_true
        self.f_refs = loop.f_ref
        self.fs_noisy = loop.fs_noise is not None
        self.fs_noise = loop.fs_noise if self.fs_noisy else np.zeros(1)
        self.env_enabled = cfg.environment.enabled
        self.max_jump = cfg.estimator.max_jump_s
        self.m_lim, self.s_lim = m.force_limit, s.force_limit
        self.mdamp, self.kd = c.master_damping_1_s, c.force_damping_1_s
        self.mcorr = c.model_correction_rad_s
        self.x_m0 = loop.x_m0
        op = loop.op
        self.op_none = op.kind == "none"
        self.op_t = np.ascontiguousarray(op.t, dtype=float)
        self.op_x = np.ascontiguousarray(op.x, dtype=float)
        self.op_n = self.op_t.shape[0]
        self.op_i = 0
        self.kh, self.bh = op.kh, op.bh
        self.rm, self.rs = m.robot, s.robot
        self.mrob = loop.model_robot
        self.has_mrob = self.mrob is not None
        self.shaper = loop.shaper
        self.lu_a, self.lu_y = loop.lpf_u.a, loop.lpf_u.y
        self.ly_a, self.ly_y = loop.lpf_y.a, loop.lpf_y.y
        rls = loop.rls
        self.rls.lam = rls.lam
        self.rls.pr_ke, self.rls.pr_be, self.rls.pr_xe = rls.prior
        self.rls.th0, self.rls.th1, self.rls.th2 = rls.theta
        for i in range(3):
            for j in range(3):
                self.rls.P[i][j] = rls.P[i][j]
        self.rls.n = rls.samples
        hist = loop.hist
        self.hx = np.ascontiguousarray(hist.x, dtype=float)
        self.hv = np.ascontiguousarray(hist.v, dtype=float)
        self.hf = np.ascontiguousarray(hist.f, dtype=float)
        self.hist.x, self.hist.v, self.hist.f = &self.hx[0], &self.hv[0], &self.hf[0]
        self.hist.n, self.hist.head = hist.n, hist.head
        self.cdob.z = self.cdob.dx = self.cdob.dv = 0.0
        self.cdob.gc = c.cdob_cutoff_rad_s
        self.cdob.a = self.cdob.gc * self.ts / (1.0 + self.cdob.gc * self.ts)
        self.cdob.mn = self.mn
        self.cdob.init = False
        self.x_mod, self.v_mod, self.a_model = loop.x_s0, 0.0, 0.0
        self.delay, self.last_raw, self.u_s_cmd = c.smith_delay_s, NAN, 0.0
        self.have_first = isfinite(loop.first_valid_s)
        for i in range(FWD_N):
            self.rxm[i] = 0.0
        for i in range(BWD_N):
            self.rxs[i] = 0.0
        self.rxm[F_X], self.rxm[F_T] = self.x_m0, NAN
        self.rxs[B_X], self.rxs[B_T] = loop.x_s0, NAN
        self.rxs[B_STAMP] = self.rxs[B_ENERGY] = NAN
        self.fwd_pkt = np.zeros(FWD_N)
        self.bwd_pkt = np.zeros(BWD_N)
        self.rec = loop.rec
        if self.rec.shape[0] < loop.n or self.rec.shape[1] < REC_WIDTH:
            raise ValueError(f"loop.rec is {self.rec.shape[0]} x {self.rec.shape[1]}: the "
                             f"loop writes {loop.n} x {REC_WIDTH}")

    def write_back(self, loop):
        """The state the Python objects keep after the run."""
        loop.lpf_u.y = self.lu_y
        loop.lpf_y.y = self.ly_y
        loop.rls.theta = [self.rls.th0, self.rls.th1, self.rls.th2]
        loop.rls.P = [[self.rls.P[i][j] for j in range(3)] for i in range(3)]
        loop.rls.samples = self.rls.n
        loop.hist.x = list(self.hx)
        loop.hist.v = list(self.hv)
        loop.hist.f = list(self.hf)
        loop.hist.head = self.hist.head

    # ---- the stages

    cdef void _measure(self, CycleVars* cv) noexcept nogil:
        """Both axes' DOB/RFOB at the sampled positions."""
        self._measure_master(cv)
        self._measure_slave(cv)

    cdef void _measure_master(self, CycleVars* cv) noexcept nogil:
        self.rm.measure(cv.x_m)
        cv.v_m = self.rm.v
        cv.fh_m = -self.rm.f_ext_est

    cdef void _measure_slave(self, CycleVars* cv) noexcept nogil:
        self.rs.measure(cv.x_s)
        cv.v_s = self.rs.v
        cv.fh_s = -self.rs.f_ext_est
        if self.fs_noisy:
            cv.fh_s = cv.fh_s + self.fs_noise[cv.k]

    cdef void _rls_reset(self) noexcept nogil:
        """The environment RLS back to its start (theta 0, P 1e9 I, no samples)."""
        cdef Py_ssize_t i, j
        self.rls.th0 = self.rls.th1 = self.rls.th2 = 0.0
        for i in range(3):
            for j in range(3):
                self.rls.P[i][j] = 1e9 if i == j else 0.0
        self.rls.n = 0

    cdef void _slave_rx(self, const double* pkt) noexcept nogil:
        cdef Py_ssize_t i
        for i in range(FWD_N):
            self.rxm[i] = pkt[i]

    cdef double _wave_slave(self, CycleVars* cv) noexcept nogil:
        """Wave variables, the slave's end: the wave u as received (rescaled, bounded), the
        slave's PD port F_s [N] (returned) on the desired position x_sd it integrates, the
        wave w sent back; x_sd pulled toward the master's position as received (the drift
        correction)."""
        cdef const double* rx = self.rxm
        cdef double u = wave_receive(&self.wrx_s, rx[F_WAVE], rx[F_T], rx[F_ENERGY], self.ts)
        cdef double f_s, w
        self.xd_sd = wave_slave_velocity(u, self.wb, self.wks, self.wbs, self.x_sd, cv.x_s,
                                         cv.v_s)
        f_s = self.wks * (self.x_sd - cv.x_s) + self.wbs * (self.xd_sd - cv.v_s)
        w = (f_s - self.wb * self.xd_sd) / self.wsb
        self.e_w_sent += 0.5 * w * w * self.ts
        self.bwd_pkt[B_WAVE] = w
        self.x_sd += self.ts * self.xd_sd
        if isfinite(rx[F_T]):
            self.x_sd += self.ts * self.w_drift * (rx[F_X] - self.x_sd)
        if self.record_energy:
            self.energy[cv.k, EW_U_OUT] = self.wrx_s.e_out
            self.energy[cv.k, EW_W_SENT] = self.e_w_sent
            self.energy[cv.k, EW_F_S] = f_s
            self.energy[cv.k, EW_XD_SD] = self.xd_sd
        return f_s

    cdef void _slave(self, CycleVars* cv) noexcept nogil:
        """The slave's law on the master's values as received (T1 ago) and its own fresh
        ones (or the wave's port; the passivity controller on it); the environment RLS in
        contact (gated by the safe start); the backward packet."""
        cdef const double* rx = self.rxm
        cdef double echo, ke, be, xe, f
        cdef double* pkt = &self.bwd_pkt[0]
        if rx[F_RESET] != self.reset_seen:
            # the master saw a wrong-delay transient: the environment model starts again
            self.reset_seen = rx[F_RESET]
            self._rls_reset()
        if self.wave:
            cv.u_s = self._wave_slave(cv)
            echo = rx[F_V]
        elif self.arch == ARCH_FOUR_CHANNEL:
            cv.u_s = self.mn * (0.5 * (self.kp * (rx[F_X] - cv.x_s)
                                       + self.kv * (rx[F_V] - cv.v_s))
                                - 0.5 * self.kf * (rx[F_F] + cv.fh_s) / self.mn)
            echo = rx[F_V]
        elif self.arch == ARCH_POSITION_FORCE:
            cv.u_s = self.mn * (self.kp * (rx[F_X] - cv.x_s) + self.kv * (rx[F_V] - cv.v_s))
            echo = rx[F_V]
        else:
            cv.u_s = rx[F_U]
            echo = rx[F_U]
        if self.pool_mode:
            # the port force u_s + f̂_s from the slave's energy pool
            pool_receive(&self.qs, rx[F_ENERGY] if isfinite(rx[F_ENERGY]) else 0.0)
            f = cv.u_s + cv.fh_s
            cv.u_s = pool_control(&self.qs, f, cv.v_s, self.ts) - cv.fh_s
            pkt[B_ENERGY] = self.qs.sent
        elif self.tdpa:
            # the port force u_s + f̂_s (the motor's, without the bias cancellation)
            self.ps.e_peer = rx[F_ENERGY] if isfinite(rx[F_ENERGY]) else 0.0
            if self.comp == COMP_SMITH_ADAPTIVE:
                # the safe start's controller: on while the master says passive, its observer
                # from a zero balance when it comes on
                if rx[F_PASSIVE] > 0.5 and not self.pc_s and self.ps.e_out > self.ps.e_peer:
                    self.ps.e_out = self.ps.e_peer
                self.pc_s = rx[F_PASSIVE] > 0.5
            if self.pc_s:
                f = cv.u_s + cv.fh_s
                cv.u_s = tdpa_control(&self.ps, f, cv.v_s, self.ts) - cv.fh_s
            pkt[B_ENERGY] = self.ps.e_in
        elif self.wave:
            pkt[B_ENERGY] = self.e_w_sent
        if self.side * cv.fh_s > self.thr and not (self.rls_gate and rx[F_VALID] < 0.5):
            rls_update(&self.rls, cv.x_s, cv.v_s, self.side * cv.fh_s)
        rls_params(&self.rls, &ke, &be, &xe)
        pkt[B_X] = cv.x_s
        pkt[B_V] = cv.v_s
        pkt[B_F] = cv.fh_s
        pkt[B_ECHO] = echo
        pkt[B_T] = rx[F_T]
        pkt[B_KE] = ke
        pkt[B_BE] = be
        pkt[B_XE] = xe
        pkt[B_STAMP] = cv.t

    cdef void _master_rx(self, const double* pkt, double t) noexcept nogil:
        cdef Py_ssize_t i
        for i in range(BWD_N):
            self.rxs[i] = pkt[i]
        self.t_rx = t

    cdef void _echo_signals(self, CycleVars* cv) noexcept nogil:
        """The slave as received, the round trip of the echoed stamp, and the estimator's
        inputs: the signal the slave echoes (v_m; u_s for force control) and its echo, both
        low-passed alike."""
        cdef double sig
        cv.x_r = self.rxs[B_X]
        cv.v_r = self.rxs[B_V]
        cv.f_r = self.rxs[B_F]
        cv.rtt_true = cv.t - self.rxs[B_T] if isfinite(self.rxs[B_T]) else NAN
        sig = cv.v_m if self.arch != ARCH_FORCE else self.u_s_cmd
        self.lu_y += self.lu_a * (sig - self.lu_y)
        cv.uf = self.lu_y
        self.ly_y += self.ly_a * (self.rxs[B_ECHO] - self.ly_y)
        cv.yf = self.ly_y

    cdef bint _delay(self, CycleVars* cv) noexcept nogil:
        """The adaptive Smith's delay: the delay source's value, through the shaper. True on
        the first accepted value."""
        cdef double src
        cdef bint accept, first = False
        if not self.adaptive:
            return False
        if self.delay_source == SRC_ECHO:
            src = cv.rtt_true
            accept = isfinite(src)
        elif self.delay_source == SRC_FUSED and isfinite(cv.rtt_true) and \
                cv.t - self.t_rx <= self.fused_age:
            # the echoed stamp, present and fresh; the correlation keeps its jump gate
            src = cv.rtt_true
            accept = True
            if isfinite(cv.raw):
                self.last_raw = cv.raw
        else:
            src = cv.raw
            accept = isfinite(cv.raw) and (
                not isfinite(self.last_raw) or fabs(cv.raw - self.last_raw) <= self.max_jump)
            if isfinite(cv.raw):
                self.last_raw = cv.raw
        if accept and not self.have_first:
            self.have_first = True
            first = True
        if accept:
            self.evidence += self.evidence_a * (1.0 - self.evidence)
        elif isfinite(cv.raw):
            # an estimate rejected by the jump gate (another delay has appeared): evidence
            # against; no estimate (flat windows at rest, weak or ambiguous peaks in contact,
            # the warm-up) says nothing
            self.evidence += self.evidence_a * (0.0 - self.evidence)
        cv.accept = accept
        self.delay = self.shaper.update(src if accept else NAN, accept, 0.0)
        if self.safe:
            self._mode()
        return first

    cdef void _mode(self) noexcept nogil:
        """The safe start: passive (no prediction, the passivity controller on) until the
        first valid delay, during a wrong-delay transient (the delay in use more than
        ``reset_rel`` of the estimate away from it: the shaper still slewing toward a new
        estimate) and while the evidence for the estimate is below the fallback's threshold
        (an exponential average, 0.2 s, of 1 for an accepted estimate and 0 for one the jump
        gate rejected; cycles without an estimate leave it).
        The slave learns the mode from the forward packet: its environment RLS learns only
        once the delay is valid and outside transients (``F_VALID``) and starts again when a
        transient ends (``F_RESET``, a count); its passivity controller is on while the
        master is passive (``F_PASSIVE``)."""
        cdef double target = self.shaper.target
        cdef bint transient = self.have_first and \
            fabs(self.delay - target) > self.reset_rel * fabs(target)
        cdef bint passive = not self.have_first or transient or \
            self.evidence < self.fallback_conf
        if passive and not self.pc_on:
            # the controller takes over from here: its observers start from a zero balance
            self._pc_rebase()
        self.passive = passive
        self.pc_on = passive or self.comp == COMP_SMITH_TDPA
        if self.in_transient and not transient:
            self.reset_count += 1.0
        self.in_transient = transient
        self.delay_valid = self.have_first and not transient

    cdef void _pc_rebase(self) noexcept nogil:
        """The master observer's balance raised to zero where negative (the passivity
        controller switched on after a mode without it; the slave's does the same when it
        learns of it)."""
        if self.pm.e_out > self.pm.e_peer:
            self.pm.e_out = self.pm.e_peer

    cdef double _env(self, double x, double v) noexcept nogil:
        """The environment model as received (Ke, Be, x_e of the backward packet) at x, v."""
        return env_force(x, v, self.rxs[B_KE], self.rxs[B_BE], self.rxs[B_XE], self.side)

    cdef void _smith(self, CycleVars* cv) noexcept nogil:
        """Smith predictor on the slave model's history, T̂ = ``delay`` back: x̃ = x_r +
        x_mod(t) - x_mod(t - T̂) (the same for v and the force)."""
        cdef Ring* h = &self.hist
        cdef Py_ssize_t ia, ib
        cdef double frac = ring_slots(h, self.delay, self.ts, &ia, &ib)
        cv.xp = cv.x_r + h.x[h.head] - lerp(h.x, ia, ib, frac)
        cv.vp = cv.v_r + h.v[h.head] - lerp(h.v, ia, ib, frac)
        if self.has_mrob:
            # Smith on the modelled RFOB force: f̃ = f_r + f_mod(t) - f_mod(t - T̂)
            cv.fpred = cv.f_r + h.f[h.head] - lerp(h.f, ia, ib, frac)
        else:
            cv.fpred = cv.f_r + self._env(cv.xp, cv.vp) - self._env(cv.x_r, cv.v_r)

    cdef void _blend(self, CycleVars* cv) noexcept nogil:
        """The safe start's move between the passive mode and the Smith: the prediction's
        share goes toward 1 (Smith) or 0 (passive) over one round trip (the delay in use),
        never switched at once."""
        cdef double rate = self.ts / (self.delay if self.delay > self.ts else self.ts)
        if self.passive:
            self.blend = self.blend - rate if self.blend > rate else 0.0
        else:
            self.blend = self.blend + rate if self.blend < 1.0 - rate else 1.0
        cv.xp = cv.x_r + self.blend * (cv.xp - cv.x_r)
        cv.vp = cv.v_r + self.blend * (cv.vp - cv.v_r)
        cv.fpred = cv.f_r + self.blend * (cv.fpred - cv.f_r)

    cdef void _compensate(self, CycleVars* cv) noexcept nogil:
        """The compensation's x̃_s, ṽ_s, f̃_s from the slave as received."""
        if self.comp == COMP_CDOB or self.comp == COMP_CDOB_TV:
            cdob_step(&self.cdob, self.a_model, cv.v_r, self.ts)
        if self.has_mrob:
            self.mrob.measure(self.x_mod)  # the actuation below sets f_prev
            ring_push(&self.hist, self.x_mod, self.mrob.v, -self.mrob.f_ext_est)
        if self.smith:
            self._smith(cv)
            if self.safe:
                self._blend(cv)
        elif self.comp == COMP_CDOB_TV:
            # the CDOB's corrections high-passed twice: the slave as received at DC
            cv.xp = cv.x_r + highpass2(&self.hp_x, self.cdob.dx)
            cv.vp = cv.v_r + highpass2(&self.hp_v, self.cdob.dv)
            cv.fpred = cv.f_r + self._env(cv.xp, cv.vp) - self._env(cv.x_r, cv.v_r)
        elif self.comp == COMP_CDOB:
            cv.xp = cv.x_r + self.cdob.dx
            cv.vp = cv.v_r + self.cdob.dv
            cv.fpred = cv.f_r + self._env(cv.xp, cv.vp) - self._env(cv.x_r, cv.v_r)
        else:
            cv.xp, cv.vp, cv.fpred = cv.x_r, cv.v_r, cv.f_r

    cdef void _advance_model(self, CycleVars* cv) noexcept nogil:
        """One period of the slave model under ``a_model``: the nominal slave with its DOB
        against the environment model (contact), or the free mass with its correction
        toward the slave as received (mass)."""
        cdef double f_app, frac
        cdef Py_ssize_t ia, ib
        cdef Ring* h = &self.hist
        if self.has_mrob:
            # the nominal slave: u + f_dis applied, the environment model pushing back
            f_app = self.mn * self.a_model + self.mrob.f_dis
            self.mrob.f_prev = f_app
            self.v_mod += self.ts * (f_app - self._env(self.x_mod, self.v_mod)) / self.mn
            self.x_mod += self.ts * self.v_mod
        else:
            self.v_mod += self.ts * self.a_model
            self.x_mod += self.ts * self.v_mod
            if self.smith and self.mcorr > 0:
                # the model T̂ ago should be the slave as received now
                frac = ring_slots(h, self.delay, self.ts, &ia, &ib)
                self.x_mod += self.mcorr * self.ts * (cv.x_r - lerp(h.x, ia, ib, frac))
                self.v_mod += self.mcorr * self.ts * (cv.v_r - lerp(h.v, ia, ib, frac))
            ring_push(h, self.x_mod, self.v_mod, 0.0)

    cdef void _master(self, CycleVars* cv) noexcept nogil:
        """The master's law on the prediction; the slave model's law fed the master's
        values without delay (a_model), the model advanced; the forward packet."""
        cdef double f_mod, t = cv.t
        cdef double mn = self.mn, kp = self.kp, kv = self.kv, kf = self.kf
        cdef double x_m = cv.x_m, v_m = cv.v_m
        cdef double* pkt = &self.fwd_pkt[0]
        cdef double w, f
        if self.wave:
            # wave variables, the master's end: F_m = b v_m + sqrt(2b) w (the channel's
            # force on the operator's side is -F_m), u = sqrt(2b) v_m + w sent
            w = wave_receive(&self.wrx_m, self.rxs[B_WAVE], self.rxs[B_STAMP],
                             self.rxs[B_ENERGY], self.ts)
            self.f_port_m = self.wb * v_m + self.wsb * w
            pkt[F_WAVE] = self.wsb * v_m + w
            self.e_u_sent += 0.5 * pkt[F_WAVE] * pkt[F_WAVE] * self.ts
            pkt[F_ENERGY] = self.e_u_sent
            cv.a_m = -self.f_port_m / mn
            if self.record_energy:
                self.energy[cv.k, EW_U_SENT] = self.e_u_sent
                self.energy[cv.k, EW_W_OUT] = self.wrx_m.e_out
                self.energy[cv.k, EW_F_M] = self.f_port_m
        elif self.arch == ARCH_FOUR_CHANNEL:
            cv.a_m = -0.5 * (kp * (x_m - cv.xp) + kv * (v_m - cv.vp)) \
                - 0.5 * kf * (cv.fh_m + cv.fpred) / mn
            if self.has_mrob:
                f_mod = -self.mrob.f_ext_est
            else:
                f_mod = self._env(self.x_mod, self.v_mod)
            self.a_model = 0.5 * (kp * (x_m - self.x_mod) + kv * (v_m - self.v_mod)) \
                - 0.5 * kf * (cv.fh_m + f_mod) / mn
        elif self.arch == ARCH_POSITION_FORCE:
            cv.a_m = -kf * (cv.fh_m + cv.fpred) / mn - self.mdamp * v_m
            self.a_model = kp * (x_m - self.x_mod) + kv * (v_m - self.v_mod)
        else:
            cv.a_m = kp * (self.x_m0 - x_m) - kv * v_m
            self.a_model = kf * (self.f_refs[cv.k] - self.side * cv.fpred) / mn * self.side - self.kd * cv.vp
            self.u_s_cmd = mn * self.a_model
        self._advance_model(cv)
        cv.u_m = mn * cv.a_m
        if self.wave:
            cv.u_m = -self.f_port_m
        if self.pool_mode:
            pool_receive(&self.qm, self.rxs[B_ENERGY] if isfinite(self.rxs[B_ENERGY]) else 0.0)
            f = cv.u_m + cv.fh_m
            cv.u_m = pool_control(&self.qm, f, v_m, self.ts) - cv.fh_m
            pkt[F_ENERGY] = self.qm.sent
        elif self.tdpa:
            # the port force u_m + f̂_m
            self.pm.e_peer = self.rxs[B_ENERGY] if isfinite(self.rxs[B_ENERGY]) else 0.0
            if self.pc_on:
                f = cv.u_m + cv.fh_m
                cv.u_m = tdpa_control(&self.pm, f, v_m, self.ts) - cv.fh_m
            pkt[F_ENERGY] = self.pm.e_in
        pkt[F_VALID] = 1.0 if self.delay_valid else 0.0
        pkt[F_RESET] = self.reset_count
        pkt[F_PASSIVE] = 1.0 if self.passive else 0.0
        pkt[F_DELAY] = self.delay
        pkt[F_X] = x_m
        pkt[F_V] = v_m
        pkt[F_F] = cv.fh_m
        pkt[F_U] = self.u_s_cmd
        pkt[F_T] = t

    cdef void _operator(self, CycleVars* cv) noexcept nogil:
        """The operator's intention x_h [m] and hand force f_h = Kh (x_h - x_m) + Bh (v_h -
        v_m) [N] (0 with operator kind none)."""
        cdef double t = cv.t, vh_op, t0, t1, x0, x1
        if self.op_none:
            cv.xh_op, cv.f_h = NAN, 0.0
            return
        while self.op_i < self.op_n and self.op_t[self.op_i] <= t:
            self.op_i += 1
        if self.op_i >= self.op_n:
            cv.xh_op, vh_op = self.op_x[self.op_n - 1], 0.0
        else:
            t0, t1 = self.op_t[self.op_i - 1], self.op_t[self.op_i]
            x0, x1 = self.op_x[self.op_i - 1], self.op_x[self.op_i]
            if t1 <= t0:
                cv.xh_op, vh_op = x1, 0.0
            else:
                vh_op = (x1 - x0) / (t1 - t0)
                cv.xh_op = x0 + vh_op * (t - t0)
        cv.f_h = self.kh * (cv.xh_op - cv.x_m) + self.bh * (vh_op - cv.v_m)

    cdef void _actuate(self, CycleVars* cv) noexcept nogil:
        """The operator's hand; each axis's force u + f_dis (non-finite to 0, clamped); the
        passivity observers on the forces applied (their energies recorded)."""
        self._actuate_master(cv)
        self._actuate_slave(cv)
        if self.tdpa and self.record_energy:
            if self.pool_mode:
                self._record_pool(cv.k, cv.f_pm, cv.f_ps)
            else:
                self._record_tdpa(cv.k, cv.f_pm, cv.f_ps)

    cdef void _actuate_master(self, CycleVars* cv) noexcept nogil:
        """The master's half of :meth:`_actuate`: the operator's hand, the master's force
        ``f_m``, its passivity observer."""
        self._operator(cv)
        if self.wave:
            # no DOB inside the wave port: the port force and the identified bias cancelled
            # (-model = f_dis + f_ext_est), the hand and the wall act on the axes themselves
            cv.f_m = _clamped(cv.u_m + (self.rm.f_dis + self.rm.f_ext_est), self.m_lim)
        else:
            cv.f_m = _clamped(cv.u_m + (self.rm.f_dis if self.rm.dob_enabled else 0.0),
                              self.m_lim)
        self.rm.f_prev = cv.f_m
        if self.tdpa:
            # the observer on the force applied (after the clamp): the motor's force less
            # the DOB's, plus the reaction force it feeds through
            cv.f_pm = cv.f_m - (self.rm.f_dis if self.rm.dob_enabled else 0.0) + cv.fh_m
            if self.pool_mode:
                pool_observe(&self.qm, cv.f_pm, cv.v_m, self.ts, self.delay)
            else:
                tdpa_observe(&self.pm, cv.f_pm, cv.v_m, self.ts)

    cdef void _actuate_slave(self, CycleVars* cv) noexcept nogil:
        """The slave's half of :meth:`_actuate`: the slave's force ``f_s``, its passivity
        observer (the delay in use as the master last sent it)."""
        if self.wave:
            cv.f_s = _clamped(cv.u_s + (self.rs.f_dis + self.rs.f_ext_est), self.s_lim)
        else:
            cv.f_s = _clamped(cv.u_s + (self.rs.f_dis if self.rs.dob_enabled else 0.0),
                              self.s_lim)
        self.rs.f_prev = cv.f_s
        if self.tdpa:
            cv.f_ps = cv.f_s - (self.rs.f_dis if self.rs.dob_enabled else 0.0) + cv.fh_s
            if self.pool_mode:
                pool_observe(&self.qs, cv.f_ps, cv.v_s, self.ts,
                             self.rxm[F_DELAY] if isfinite(self.rxm[F_DELAY]) else 0.0)
            else:
                tdpa_observe(&self.ps, cv.f_ps, cv.v_s, self.ts)

    cdef void _record_pool(self, Py_ssize_t k, double f_pm, double f_ps) noexcept nogil:
        cdef double* e = &self.energy[k, 0]
        e[EP_IN_M] = self.qm.e_in
        e[EP_OUT_M] = self.qm.e_out
        e[EP_IN_S] = self.qs.e_in
        e[EP_OUT_S] = self.qs.e_out
        e[EP_POOL_M] = self.qm.pool
        e[EP_POOL_S] = self.qs.pool
        e[EP_F_M] = f_pm
        e[EP_F_S] = f_ps
        e[EP_SENT_M] = self.qm.sent
        e[EP_SENT_S] = self.qs.sent
        e[EP_GOT_M] = self.qm.got
        e[EP_GOT_S] = self.qs.got
        e[EP_PASSIVE] = 1.0 if self.passive else 0.0

    cdef void _record_tdpa(self, Py_ssize_t k, double f_pm, double f_ps) noexcept nogil:
        cdef double* e = &self.energy[k, 0]
        e[ET_IN_M] = self.pm.e_in
        e[ET_OUT_M] = self.pm.e_out
        e[ET_IN_S] = self.ps.e_in
        e[ET_OUT_S] = self.ps.e_out
        e[ET_PEER_M] = self.pm.e_peer
        e[ET_PEER_S] = self.ps.e_peer
        e[ET_F_M] = f_pm
        e[ET_F_S] = f_ps
        e[ET_PC_M] = self.pm.e_pc
        e[ET_PC_S] = self.ps.e_pc
        e[ET_PASSIVE] = 1.0 if self.pc_on else 0.0
        e[ET_PASSIVE_S] = 1.0 if self.pc_s else 0.0

    cdef void _record(self, CycleVars* cv, double f_env) noexcept nogil:
        """One row of the record buffer."""
        cdef double* r = &self.rec[cv.k, 0]
        cdef double pen
        r[R_T] = cv.t
        r[R_XH] = cv.xh_op
        r[R_FH] = cv.f_h
        r[R_XM] = cv.x_m
        r[R_VM] = cv.v_m
        r[R_XS] = cv.x_s
        r[R_VS] = cv.v_s
        r[R_XMRX] = self.rxm[F_X]
        r[R_XSRX] = cv.x_r
        r[R_XSPRED] = cv.xp
        r[R_FHM] = cv.fh_m
        r[R_FHS] = cv.fh_s
        r[R_FHSRX] = cv.f_r
        r[R_FHSPRED] = cv.fpred
        r[R_FENV] = f_env
        r[R_UM] = cv.u_m
        r[R_US] = cv.u_s
        r[R_RTT] = cv.rtt_true
        r[R_RTTEST] = cv.raw
        r[R_DELAY] = self.delay
        r[R_KEHAT] = self.rxs[B_KE]
        if self.env_enabled:
            pen = self.side * (cv.x_s - self.xe_true[cv.k])
            r[R_PEN] = pen if pen > 0.0 else 0.0
        else:
            r[R_PEN] = 0.0
        r[R_FHMRX] = self.rxm[F_F]


def run_cycles(loop, should_stop):
    """Run ``loop`` (a :class:`hil.bilateral.BilateralLoop`) to its end or a stop; returns
    ``(outcome, stop_reason, rows)`` with the rows written into ``loop.rec``."""
    cdef _Core core = _Core(loop)
    cdef CycleVars cv
    cdef Py_ssize_t n = loop.n
    cdef double ts = loop.ts
    m, s = loop.m, loop.s
    cdef double m_lo = m.lo, m_hi = m.hi, s_lo = s.lo, s_hi = s.hi
    estimator = loop.estimator
    est_update = estimator.update if estimator is not None else None
    fwd, bwd = loop.fwd, loop.bwd
    fwd_push, fwd_receive = fwd.py_push, fwd.py_receive
    bwd_push, bwd_receive = bwd.py_push, bwd.py_receive
    cdef double[::1] fwd_out = fwd.out
    cdef double[::1] bwd_out = bwd.out
    if fwd.width != FWD_N or bwd.width != BWD_N:
        raise ValueError(f"the delay lines carry {fwd.width} and {bwd.width} values: the loop "
                         f"sends {FWD_N} and {BWD_N}")
    fwd_pkt, bwd_pkt = core.fwd_pkt.base, core.bwd_pkt.base
    cdef double[::1] d1 = np.ascontiguousarray(loop.d1, dtype=float)
    cdef double[::1] d2 = np.ascontiguousarray(loop.d2, dtype=float)
    cdef double lag
    outcome, reason = "completed", ""
    cv.k = 0
    try:
        while cv.k < n:
            loop.rows = cv.k  # rows complete so far (what a drive error leaves on disk)
            cv.t = cv.k * ts
            if should_stop():
                outcome, reason = "interrupted", "interrupted"
                break
            # ---- sense
            fb_m = m.drive.sample()
            fb_s = s.drive.sample()
            cv.x_m = fb_m.position_m
            cv.x_s = fb_s.position_m
            if not (isfinite(cv.x_m) and isfinite(cv.x_s)):
                outcome, reason = "safety_stop", "non-finite position"
                break
            if not (m_lo <= cv.x_m <= m_hi) or not (s_lo <= cv.x_s <= s_hi):
                outcome, reason = "safety_stop", (
                    f"position limit: x_m {cv.x_m:.4g} m, x_s {cv.x_s:.4g} m at t {cv.t:.3f} s")
                break
            core._measure(&cv)
            # ---- slave side: the master's packet, the slave's control, the feedback
            if fwd_receive(cv.t):
                core._slave_rx(&fwd_out[0])
            core._slave(&cv)
            bwd_push(cv.k, cv.t, d2[cv.k], bwd_pkt)
            # ---- master side: the slave's packet, the estimate, the compensation, control
            if bwd_receive(cv.t):
                core._master_rx(&bwd_out[0], cv.t)
            core._echo_signals(&cv)
            cv.raw = NAN
            if est_update is not None:
                lag = est_update(cv.uf, cv.yf)
                cv.raw = lag * ts if isfinite(lag) else NAN
            if core._delay(&cv):
                loop.first_valid_s = cv.t
            core._compensate(&cv)
            core._master(&cv)
            fwd_push(cv.k, cv.t, d1[cv.k], fwd_pkt)
            # ---- actuate: u + DOB, the operator's hand on the master
            core._actuate(&cv)
            m.drive.command(cv.f_m + cv.f_h)
            s.drive.command(cv.f_s)
            core._record(&cv, fb_s.contact_force_N)
            cv.k += 1
            if not (isfinite(cv.u_m) and isfinite(cv.u_s)):
                outcome, reason = "safety_stop", "non-finite force"
                break
    finally:
        core.write_back(loop)
    return outcome, reason, cv.k


cdef double[::1] _packet(object pkt, Py_ssize_t n, str what):
    """``pkt`` as the contiguous float64 array of a ``what`` packet of ``n`` values."""
    cdef double[::1] p = np.ascontiguousarray(pkt, dtype=float)
    if p.shape[0] != n:
        raise ValueError(f"a {what} packet of {p.shape[0]} values: {n} expected")
    return p


cdef class SplitStages:
    """One node's half of the bilateral cycle, for a loop split over a real link
    (:mod:`hil.node.bilateral`): the same stages, in the same order, as :func:`run_cycles`
    runs for that side, with the other side's packet as the transport delivered it.

    ``side`` ``"slave"`` (the robot node): :meth:`slave_cycle` measures the slave, takes the
    master's packet (or None: nothing new), runs the slave's law and its passivity
    controller, fills :attr:`bwd` (``BWD_N`` values) and returns the slave's force.
    ``side`` ``"master"``: :meth:`master_receive` measures the master and takes the slave's
    packet, returning the estimator's inputs; :meth:`master_control` (the estimator's raw
    estimate [s] or nan) runs the delay, the compensation, the master's law and actuation,
    fills :attr:`fwd` (``FWD_N``), writes row ``k`` of ``loop.rec`` and returns the force for
    the master drive (the controller's plus the operator's hand) [N].

    On the master's rows the slave's columns (``x_s``, ``v_s``, ``f_hat_s``, the penetration)
    are the slave's values as received, ``u_s`` and ``x_m_rx``/``f_hat_m_rx`` are nan (the
    robot node records its own). The passivity methods' energies are not recorded
    (``loop.energy``), each node holding only its own port.
    """
    cdef _Core core
    cdef CycleVars cv
    cdef readonly str side
    cdef readonly object fwd, bwd
    cdef Py_ssize_t n
    cdef double ts

    def __init__(self, loop, str side):
        if side not in ("master", "slave"):
            raise ValueError(f"side {side!r}: master or slave")
        self.core = _Core(loop)
        self.core.record_energy = False
        self.side = side
        self.n = loop.n
        self.ts = loop.ts
        self.fwd = self.core.fwd_pkt.base
        self.bwd = self.core.bwd_pkt.base
        self.cv.raw = NAN
        self.cv.u_s = NAN
        if side == "master":
            # what the slave received is not known here
            self.core.rxm[F_X] = NAN
            self.core.rxm[F_F] = NAN

    cdef void _at(self, Py_ssize_t k):
        # the arrays indexed by cycle (noise, force reference, true surface) end at n - 1
        self.cv.k = k if k < self.n else self.n - 1
        if self.cv.k < 0:
            self.cv.k = 0
        self.cv.t = k * self.ts

    def slave_cycle(self, Py_ssize_t k, double x_s, pkt):
        """Cycle ``k`` of the slave at its sampled position ``x_s`` [m], ``pkt`` the master's
        newest packet delivered this cycle (``FWD_N`` values) or None: the slave's force
        [N] (``u_s + f_dis``, clamped; the drive's command). :attr:`bwd` holds the packet to
        send."""
        cdef double[::1] p
        self._at(k)
        self.cv.x_s = x_s
        self.core._measure_slave(&self.cv)
        if pkt is not None:
            p = _packet(pkt, FWD_N, "forward")
            self.core._slave_rx(&p[0])
        self.core._slave(&self.cv)
        self.core._actuate_slave(&self.cv)
        return self.cv.f_s

    def slave_values(self):
        """The slave's last cycle: (v_s [m/s], f̂_s [N], u_s [N], f_dis [N])."""
        return self.cv.v_s, self.cv.fh_s, self.cv.u_s, self.core.rs.f_dis

    def master_receive(self, Py_ssize_t k, double x_m, pkt):
        """Cycle ``k`` of the master at its sampled position ``x_m`` [m], ``pkt`` the slave's
        newest packet delivered this cycle (``BWD_N`` values) or None: the estimator's
        inputs (u_f, y_f)."""
        cdef double[::1] p
        self._at(k)
        self.cv.x_m = x_m
        self.core._measure_master(&self.cv)
        if pkt is not None:
            p = _packet(pkt, BWD_N, "backward")
            self.core._master_rx(&p[0], self.cv.t)
        self.core._echo_signals(&self.cv)
        return self.cv.uf, self.cv.yf

    def master_control(self, double raw, double f_env):
        """The rest of the master's cycle after :meth:`master_receive`: ``raw`` the
        estimator's estimate [s] (nan: none), ``f_env`` the slave's true environment force
        as received [N] (recorded). Returns (the master drive's force [N], whether this was
        the first accepted delay)."""
        cdef bint first
        cdef _Core core = self.core
        self.cv.raw = raw
        first = core._delay(&self.cv)
        core._compensate(&self.cv)
        core._master(&self.cv)
        core._actuate_master(&self.cv)
        self.cv.x_s = core.rxs[B_X]
        self.cv.v_s = core.rxs[B_V]
        self.cv.fh_s = core.rxs[B_F]
        self.cv.u_s = NAN
        core._record(&self.cv, f_env)
        return self.cv.f_m + self.cv.f_h, first

    @property
    def forces_finite(self):
        """Whether the last cycle's controller forces were finite (the run stops otherwise)."""
        if self.side == "master":
            return bool(isfinite(self.cv.u_m))
        return bool(isfinite(self.cv.u_s))

    def write_back(self, loop):
        """The state the Python objects keep after the run (:meth:`_Core.write_back`)."""
        self.core.write_back(loop)


def highpass2_response(x, double a):
    """The cdob_tv kernel's (1 - P)^2 (``_cdob.pxd`` ``highpass2``, low-pass coefficient
    ``a``) over the samples ``x``, for tests: the output array."""
    cdef HighPass2 h = HighPass2(a=a, s1=0.0, s2=0.0)
    cdef double[::1] xv = np.ascontiguousarray(x, dtype=float)
    out = np.empty(xv.shape[0])
    cdef double[::1] ov = out
    cdef Py_ssize_t i
    for i in range(xv.shape[0]):
        ov[i] = highpass2(&h, xv[i])
    return out
