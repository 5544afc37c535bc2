# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True, initializedcheck=False
"""The in-process part of one control cycle (compiled): robot side, emulated network, master.

:meth:`LoopCore.cycle` runs one cycle as named stages, in the one order that defines it:

1. **measure**: the robot side measures the sampled position (velocity, DOB, RFOB) and sends
   feedback (x, v, f_ext_est, echo of the command it applied over the period that just ended)
   into the backward delay line; the master receives the newest delivered feedback and measures
   the round trip from the echo;
2. **gate**: the delay estimator's step and its gates (contact, acceptance delay, isolated
   jumps), and the choice of the delay source;
3. **shape**: the low-confidence policy and the delay shaper;
4. **master**: prediction and PD, u sent into the forward delay line;
5. **actuate**: the robot side receives the newest delivered command and returns the force to
   apply over the next period (u_d + f_dis, clamped);
6. **safety**: limits and non-finite values stop the run;
7. **record**: one row of the record buffer (columns in :data:`ALL_COLUMNS`).

The session calls ``drive.sample()`` before and ``drive.command()`` after :meth:`LoopCore.cycle`;
on the direct backend in lockstep :meth:`LoopCore.run_block` runs whole blocks of cycles against
the plant kernel without Python in between (same stages, same recording).

Memory does not grow with the run: the per-cycle inputs (reference x_ref, v_ref and the link's
base delays) live in a ring table of a few blocks that the core refills, a block at a time, from
a ``source(k0, k1)`` callable; the ring also keeps ``history`` cycles behind the current one.
"""
from libc.math cimport fabs, NAN, isfinite
from libc.stdint cimport uint64_t, int64_t
from estimator_cy._control cimport (RobotSide, MasterSide, DelayShaper, KIND_SMITH, KIND_CDOB,
                                    KIND_SMITH_ADAPTIVE)
from estimator_cy._delay_estimator cimport ConsensusEstimator, DelayEstimator, R_COUNT
from estimator_cy._rng cimport gauss, uniform
from virtual_servo._plant cimport Plant
import numpy as np

from estimator_cy.reference import REASONS as ESTIMATOR_REASONS


cdef enum:
    # Column: the record buffer's, samples.csv then diagnostics.csv (anonymous: memoryview
    # indices)
    C_T, C_XREF, C_VREF, C_X, C_V, C_XFB, C_XPRED, C_U, C_UF, C_YF, C_D, C_RTT, C_RTTEST, C_R,
    C_FAPP, C_FDIS, C_FEXT, C_FEXTEST,
    C_RTTCORR, C_RTTECHO, C_REASON, C_FRESH, C_LATE, C_FWDAGE, C_CONF,
    NCOL

cdef enum:
    N_SAMPLE_COLUMNS = C_RTTCORR  # the columns of samples.csv come first

cdef enum:
    # InputColumn: the input table's
    I_XREF, I_VREF, I_FWD, I_BWD, NINPUT

cdef enum LoopReason:
    # gate reasons this loop adds after the estimator's own
    R_CONTACT = R_COUNT
    R_OFF
    R_NREASONS

cdef enum DelaySource:
    SRC_CORRELATION, SRC_ECHO, SRC_FUSED

cdef enum LowConfidencePolicy:
    LOWCONF_HOLD, LOWCONF_CDOB, LOWCONF_STOP

cpdef enum StopCode:
    STOP_NONE
    STOP_POSITION
    STOP_FOLLOWING
    STOP_FORCE
    STOP_CONFIDENCE
    STOP_NONFINITE_POSITION
    STOP_NONFINITE_REFERENCE
    STOP_NONFINITE_FORCE


# ---- the Python name tables, built once from the enums
cdef dict _column_names = {
    C_T: "t", C_XREF: "x_ref", C_VREF: "v_ref", C_X: "x", C_V: "v", C_XFB: "x_fb",
    C_XPRED: "x_pred", C_U: "u", C_UF: "u_f", C_YF: "y_f", C_D: "d_cdob", C_RTT: "rtt_true",
    C_RTTEST: "rtt_est", C_R: "est_r", C_FAPP: "f_applied", C_FDIS: "f_dis", C_FEXT: "f_ext",
    C_FEXTEST: "f_ext_est", C_RTTCORR: "rtt_corr", C_RTTECHO: "rtt_echo",
    C_REASON: "est_reason", C_FRESH: "fresh", C_LATE: "lateness_s", C_FWDAGE: "fwd_age",
    C_CONF: "confidence"}
assert sorted(_column_names) == list(range(<int>NCOL))
ALL_COLUMNS = tuple(_column_names[i] for i in range(<int>NCOL))
COLUMNS = ALL_COLUMNS[:N_SAMPLE_COLUMNS]  # samples.csv
EXTRA_COLUMNS = ALL_COLUMNS[N_SAMPLE_COLUMNS:]  # diagnostics.csv

assert len(ESTIMATOR_REASONS) == R_COUNT
cdef dict _loop_reason_names = {R_CONTACT: "contact", R_OFF: "off"}
# the estimator's gate reasons, then the ones this loop adds
REASONS = tuple(ESTIMATOR_REASONS[i] if i < <int>R_COUNT else _loop_reason_names[i]
                for i in range(<int>R_NREASONS))

DELAY_SOURCES = {"correlation": <int>SRC_CORRELATION, "echo": <int>SRC_ECHO,
                 "fused": <int>SRC_FUSED}
LOW_CONFIDENCE_POLICIES = {"hold": <int>LOWCONF_HOLD, "cdob": <int>LOWCONF_CDOB,
                           "stop": <int>LOWCONF_STOP}

# the stop codes as module ints, one name per member (STOP_POSITION, ...)
globals().update({m.name: int(m) for m in StopCode})
STOP_REASONS = {
    <int>STOP_POSITION: "soft_position_limit",
    <int>STOP_FOLLOWING: "following_error",
    <int>STOP_FORCE: "force_limit",
    <int>STOP_CONFIDENCE: "low_estimator_confidence",
    <int>STOP_NONFINITE_POSITION: "non-finite position (nan/inf from the drive)",
    <int>STOP_NONFINITE_REFERENCE: "non-finite reference (x_ref/v_ref nan/inf)",
    <int>STOP_NONFINITE_FORCE: "non-finite force (controller output nan/inf)"}


cdef class DelayLine:
    """One direction of the emulated network: packets of ``width`` doubles.

    push(t, delay, ...) sends a packet at time t [s] that arrives at t + delay (+ seeded
    Gaussian jitter, clipped at zero), unless it is lost (seeded, probability ``loss``).
    receive(t) delivers the newest packet that has arrived by t; older packets still in flight
    are dropped then, so delivery never reorders. Without a new packet the receiver keeps the
    last values.
    """
    cdef double[:, ::1] payload
    cdef double[::1] arrival
    cdef int64_t[::1] seq
    cdef Py_ssize_t cap, head, size
    cdef readonly Py_ssize_t width
    cdef readonly double jitter, loss
    cdef uint64_t rng
    cdef readonly double[::1] out
    cdef readonly int64_t out_seq
    cdef readonly int64_t sent, lost, dropped, delivered, overflow

    def __init__(self, Py_ssize_t capacity, Py_ssize_t width, double jitter_s=0.0,
                 double loss_probability=0.0, unsigned long long seed=0):
        if capacity < 1:
            raise ValueError(f"DelayLine: capacity must be >= 1 packets, got {capacity}")
        self.cap = capacity
        self.width = width
        self.payload = np.zeros((capacity, width))
        self.arrival = np.zeros(capacity)
        self.seq = np.zeros(capacity, dtype=np.int64)
        self.out = np.full(width, NAN)
        self.jitter = jitter_s
        self.loss = loss_probability
        self.rng = seed * <uint64_t>0x2545F4914F6CDD1D + <uint64_t>0x1234567
        self.head = 0
        self.size = 0
        self.out_seq = -1
        self.sent = self.lost = self.dropped = self.delivered = self.overflow = 0

    cdef void push(self, int64_t seq, double t, double delay, double* values) noexcept nogil:
        # ring indices wrap by one subtraction (head < cap, size <= cap): no division
        cdef Py_ssize_t i, j, cap = self.cap
        cdef double arr
        cdef double* arrival = &self.arrival[0]
        cdef double* row
        self.sent += 1
        if self.loss > 0.0 and uniform(&self.rng) < self.loss:
            self.lost += 1
            return
        if self.jitter > 0.0:
            delay += self.jitter * gauss(&self.rng)
            if delay < 0.0:
                delay = 0.0
        arr = t + delay
        # Packets in flight that would arrive no earlier than this newer one can never be
        # delivered (delivery does not reorder): drop them now, so the queue stays sorted by
        # arrival time and receive() is O(1) amortised.
        while self.size > 0:
            i = self.head + self.size - 1
            if i >= cap:
                i -= cap
            if not (arrival[i] >= arr):
                break
            self.size -= 1
            self.dropped += 1
        if self.size == cap:
            self.head += 1
            if self.head == cap:
                self.head = 0
            self.size -= 1
            self.overflow += 1
        i = self.head + self.size
        if i >= cap:
            i -= cap
        arrival[i] = arr
        self.seq[i] = seq
        row = &self.payload[i, 0]
        for j in range(self.width):
            row[j] = values[j]
        self.size += 1

    cdef bint receive(self, double t) noexcept nogil:
        cdef Py_ssize_t n = 0, i, j, cap = self.cap
        cdef double tt = t + 1e-9
        cdef const double* arrival = &self.arrival[0]
        cdef const double* row
        cdef double* out
        while n < self.size:
            i = self.head + n
            if i >= cap:
                i -= cap
            if not (arrival[i] <= tt):
                break
            n += 1
        if n == 0:
            return False
        i = self.head + n - 1
        if i >= cap:
            i -= cap
        row = &self.payload[i, 0]
        out = &self.out[0]
        for j in range(self.width):
            out[j] = row[j]
        self.out_seq = self.seq[i]
        self.dropped += n - 1
        self.delivered += 1
        self.head += n
        if self.head >= cap:
            self.head -= cap
        self.size -= n
        return True

    def py_push(self, int seq, double t, double delay, values):
        cdef double[::1] v = np.ascontiguousarray(values, dtype=float)
        self.push(seq, t, delay, &v[0])

    def py_receive(self, double t):
        """Python entry: True when a new packet was delivered at time t [s]."""
        return self.receive(t)

    @property
    def in_flight(self):
        return self.size


cdef struct CycleVars:
    # what one cycle's stages hand each other
    Py_ssize_t k, ii, row
    double t, x, f_ext_true, lateness_s
    bint fresh
    double x_ref, v_ref, x_fb, v_fb
    double rtt_echo, rtt_corr, r, reason
    bint accept
    double delay, f


cdef class LoopCore:
    """Robot side + network + master for one session; see the module docstring for the order."""
    cdef readonly RobotSide robot
    cdef readonly MasterSide master
    cdef readonly DelayShaper shaper
    cdef readonly DelayLine forward, backward
    cdef readonly object estimator
    # the estimator when it is one of the compiled ones: stepped without Python
    cdef DelayEstimator est
    cdef ConsensusEstimator cons
    cdef readonly object params
    cdef readonly double ts
    cdef double[:, ::1] inputs
    cdef public object source
    cdef readonly Py_ssize_t block, history, filled
    cdef Py_ssize_t mask
    cdef readonly double[:, ::1] rec
    cdef readonly Py_ssize_t n, k
    # the record row of cycle row_k (the next one when the cycles run in order)
    cdef Py_ssize_t row_k, row_next
    # safety
    cdef readonly double force_limit, min_pos, max_pos, following_limit
    cdef readonly Py_ssize_t force_limit_cycles, saturated_cycles
    cdef readonly bint stopped
    cdef readonly int stop_code
    # delay source and shaping
    cdef readonly int delay_source
    cdef readonly bint adaptive, estimate
    cdef readonly double fixed_delay
    cdef readonly Py_ssize_t echo_fresh_cycles
    # estimate gates
    cdef readonly double contact_threshold, contact_a, fext_filtered, max_jump, last_raw
    cdef readonly Py_ssize_t contact_hold, contact_left, window, gap_margin
    cdef double[::1] pend_val
    cdef Py_ssize_t pend_len, pend_pos, pend_clean
    # low confidence
    cdef readonly int low_conf_policy
    cdef readonly Py_ssize_t low_conf_cycles, low_conf_count
    cdef readonly bint fallback_active, conf_armed
    cdef readonly double low_conf_below, conf_hysteresis
    # safe start: the CDOB until the delay source is confirmed (and after a CDOB fallback)
    cdef readonly bint safe_start, start_active
    cdef readonly Py_ssize_t confirm_cycles, confirm_count, handover_k, handovers, cdob_cycles
    cdef readonly Py_ssize_t fallbacks
    # link state
    cdef readonly double u_d, x_init
    cdef readonly int64_t applied_seq, echo_seq
    cdef readonly Py_ssize_t echo_age
    cdef double fb_x, fb_v, fb_fext
    # the master node's: the round trip [s] of the newest feedback when it was delivered
    cdef readonly double remote_rtt

    def __init__(self, RobotSide robot, MasterSide master, DelayShaper shaper,
                 DelayLine forward, DelayLine backward, estimator, source,
                 double[:, ::1] rec, params):
        """``params``: a :class:`hil.loop_params.LoopParams` (SI, counts in cycles)."""
        cdef Py_ssize_t size = 1
        cdef Py_ssize_t block = params.block_cycles, history = params.history_cycles
        cdef Py_ssize_t cycles = params.cycles
        cdef double ts = params.sample_time_s
        if rec.shape[1] != NCOL:
            raise ValueError(f"record buffer needs {NCOL} columns")
        if block < 1 or history < 0 or cycles < 0:
            raise ValueError("LoopCore: block must be >= 1, history and cycles >= 0")
        # a block is written over the oldest rows: room for a block and the history
        while size < block + history:
            size *= 2
        self.params = params
        self.robot = robot
        self.master = master
        self.shaper = shaper
        self.forward = forward
        self.backward = backward
        self.estimator = estimator
        self.est = estimator if type(estimator) is DelayEstimator else None
        self.cons = estimator if type(estimator) is ConsensusEstimator else None
        self.estimate = estimator is not None
        self.ts = ts
        self.source = source
        self.block = block
        self.history = history
        self.inputs = np.full((size, NINPUT), NAN)
        self.mask = size - 1
        self.filled = 0
        self.rec = rec
        self.n = cycles
        self.k = 0
        self.row_k = 0
        self.row_next = 0
        self.force_limit = params.force_limit_N
        self.min_pos = params.min_position_m
        self.max_pos = params.max_position_m
        self.following_limit = params.following_error_m
        self.force_limit_cycles = params.force_limit_cycles
        self.saturated_cycles = 0
        self.stopped = False
        self.stop_code = STOP_NONE
        self.delay_source = params.delay_source
        self.adaptive = params.adaptive
        self.fixed_delay = params.fixed_delay_s
        self.echo_fresh_cycles = params.echo_fresh_cycles
        self.contact_threshold = params.contact_threshold_N
        self.contact_hold = params.contact_hold_cycles
        self.window = params.window_cycles
        self.gap_margin = params.gap_margin_cycles
        self.contact_left = 0
        self.low_conf_policy = params.low_conf_policy
        self.low_conf_cycles = params.low_conf_cycles
        self.low_conf_count = 0
        self.fallback_active = False
        # the confidence threshold acts once an accepted estimate has found the confidence at
        # or above it (not in warm-up)
        self.low_conf_below = params.low_conf_below
        self.conf_hysteresis = params.confidence_hysteresis
        self.conf_armed = False
        # the self-correcting Smith's safe start: the CDOB needs no delay; the Smith takes
        # over once confirm_cycles consecutive delays have been accepted
        self.safe_start = params.safe_start
        self.start_active = self.safe_start
        self.confirm_cycles = params.safe_start_confirm_cycles
        self.confirm_count = 0
        self.handover_k = -1
        self.handovers = 0
        self.cdob_cycles = 0
        self.fallbacks = 0
        if self.start_active:
            self.master.kind = KIND_CDOB
            self.master.last_kind = KIND_CDOB
        self.u_d = 0.0
        self.applied_seq = -1
        self.echo_seq = -1
        self.echo_age = 0
        self.fb_x = NAN
        self.fb_v = 0.0
        self.fb_fext = 0.0
        self.remote_rtt = NAN
        self.x_init = params.x_init_m
        # Correlation estimates wait accept_delay cycles before they reach the shaper, and are
        # discarded if contact shows up meanwhile: contact corrupts the window before the
        # (delayed, thresholded) reaction force reveals it.
        self.pend_len = params.accept_delay_cycles + 1
        self.contact_a = params.contact_filter_rad_s * ts / (1.0 + params.contact_filter_rad_s * ts)
        self.fext_filtered = 0.0
        self.max_jump = params.max_jump_s
        self.last_raw = NAN
        self.pend_val = np.full(self.pend_len, NAN)
        self.pend_pos = 0
        self.pend_clean = 0

    cdef int _refill(self, Py_ssize_t k) except -1:
        """Fill the input table up to (at least) cycle k from ``source``, a block at a time."""
        cdef Py_ssize_t k0, k1, i, m
        cdef double[:, ::1] blk
        while self.filled <= k and self.filled < self.n:
            k0 = self.filled
            k1 = min(self.n, k0 + self.block)
            blk = np.ascontiguousarray(self.source(k0, k1), dtype=np.float64)
            if blk.shape[0] != k1 - k0 or blk.shape[1] != NINPUT:
                raise ValueError(f"input source gave shape ({blk.shape[0]}, {blk.shape[1]}) "
                                 f"for cycles {k0}:{k1}, expected ({k1 - k0}, {NINPUT})")
            # the block lands at k0 & mask, wrapping around the ring at most once
            i = k0 & self.mask
            m = min(k1 - k0, self.mask + 1 - i)
            self.inputs[i:i + m, :] = blk[:m, :]
            if m < k1 - k0:
                self.inputs[:k1 - k0 - m, :] = blk[m:, :]
            self.filled = k1
        return 0

    def fill(self, Py_ssize_t k):
        """Make sure cycle k (< n) is in the input table (refilled a block at a time)."""
        if k >= self.filled:
            self._refill(k)

    def input_row(self, Py_ssize_t k):
        """(x_ref [m], v_ref [m/s], forward delay [s], backward delay [s]) of cycle k, while it
        is in the table (the current block and ``history`` cycles behind it)."""
        if not (0 <= k < self.filled and k >= self.filled - (self.mask + 1)):
            raise IndexError(f"cycle {k} is not in the input table")
        i = k & self.mask
        return tuple(self.inputs[i, j] for j in range(<int>NINPUT))

    # ---------------------------------------------------------------- the stages
    cdef void _measure(self, CycleVars* cv) noexcept nogil:
        """Robot side measures and sends feedback (with the echo of the command applied last
        period); the master receives the newest delivered feedback."""
        cdef double fb[4]
        # stale feedback is not a measurement: the observers hold, the next difference spans
        # the gap
        if cv.fresh:
            self.robot.measure(cv.x)
        else:
            self.robot.gap += 1
            cv.x = self.robot.x_prev
        fb[0] = cv.x
        fb[1] = self.robot.v
        fb[2] = self.robot.f_ext_est
        fb[3] = <double>self.applied_seq
        self.backward.push(cv.k, cv.t, self.inputs[cv.ii, I_BWD], fb)
        if self.backward.receive(cv.t):
            self.fb_x = self.backward.out[0]
            self.fb_v = self.backward.out[1]
            self.fb_fext = self.backward.out[2]
            self.echo_seq = <int64_t>self.backward.out[3]
            if self.echo_seq >= 0:
                self.echo_age = 0
        else:
            self.echo_age += 1
        cv.x_fb = self.fb_x if isfinite(self.fb_x) else self.x_init
        cv.v_fb = self.fb_v
        if self.echo_seq >= 0:
            cv.rtt_echo = (cv.k - self.echo_seq - 1) * self.ts

    cdef void _receive_remote(self, CycleVars* cv, bint new, double x, double v, double fext,
                              double echo_seq, double rtt_s) noexcept nogil:
        """The master node's measure stage: the robot's newest feedback as the transport (and
        the impairment on top) delivered it, with its measured round trip rtt_s [s] (grown by
        one period for every cycle without a newer one, as the in-process echo does)."""
        if new:
            self.fb_x = x
            self.fb_v = v
            self.fb_fext = fext
            self.echo_seq = <int64_t>echo_seq
            self.applied_seq = self.echo_seq
            self.remote_rtt = rtt_s
            if self.echo_seq >= 0:
                self.echo_age = 0
        else:
            self.echo_age += 1
        cv.x_fb = self.fb_x if isfinite(self.fb_x) else self.x_init
        cv.v_fb = self.fb_v
        if self.echo_seq >= 0 and isfinite(self.remote_rtt):
            cv.rtt_echo = self.remote_rtt + self.echo_age * self.ts

    cdef int _estimator_step(self, CycleVars* cv) except -1 nogil:
        """One estimator sample: rtt_corr [s], r and the gate reason into cv."""
        cdef double lag
        if self.est is not None:
            lag = self.est._step(self.master.u_f, self.master.y_f)
            cv.r = self.est._rmax
            cv.reason = self.est._reason
        elif self.cons is not None:
            lag = self.cons._step(self.master.u_f, self.master.y_f)
            cv.r = self.cons.primary._rmax
            cv.reason = self.cons._reason
        else:
            with gil:
                lag = self.estimator.update(self.master.u_f, self.master.y_f)
                cv.r = self.estimator.r_max
                cv.reason = self.estimator.reason_code
        cv.rtt_corr = lag * self.ts
        if self.contact_left > 0:
            cv.reason = <double>R_CONTACT
            # a peak tracked through corrupted windows is not evidence afterwards
            if self.est is not None:
                self.est._release_track()
            elif self.cons is not None:
                self.cons._release_track()
            else:
                with gil:
                    self.estimator.release_track()
        return 0

    cdef int _gate(self, CycleVars* cv) except -1 nogil:
        """Contact, the estimator and its gates; the delay source's delay and whether it is
        accepted."""
        cdef bint contact
        cdef double lag
        self.fext_filtered += self.contact_a * (self.fb_fext - self.fext_filtered)
        contact = fabs(self.fext_filtered) > self.contact_threshold
        if contact:
            self.contact_left = self.contact_hold
        elif self.contact_left > 0:
            self.contact_left -= 1
        if self.estimate:
            self._estimator_step(cv)
        if self.contact_left > 0:
            self.pend_clean = 0
        elif self.pend_clean < self.pend_len:
            self.pend_clean += 1
        self.pend_val[self.pend_pos] = cv.rtt_corr
        self.pend_pos += 1
        if self.pend_pos == self.pend_len:
            self.pend_pos = 0
        # oldest pending estimate, usable only if no contact was seen since it was made
        cv.rtt_corr = self.pend_val[self.pend_pos] if self.pend_clean >= self.pend_len else NAN
        # consistency gate: an isolated jump (a spurious peak for one evaluation) is ignored;
        # a real change of delay is accepted from its second consistent estimate on
        if isfinite(cv.rtt_corr):
            lag = cv.rtt_corr
            if not (fabs(cv.rtt_corr - self.last_raw) <= self.max_jump):
                cv.rtt_corr = NAN
            self.last_raw = lag
        cv.accept = False
        cv.delay = cv.rtt_corr
        if self.delay_source == SRC_CORRELATION:
            cv.accept = isfinite(cv.rtt_corr) and self.contact_left == 0
        elif self.delay_source == SRC_ECHO:
            cv.delay = cv.rtt_echo
            cv.accept = isfinite(cv.delay)
        else:
            if isfinite(cv.rtt_echo) and self.echo_age < self.echo_fresh_cycles:
                cv.delay = cv.rtt_echo
                cv.accept = True
            else:
                cv.accept = isfinite(cv.rtt_corr) and self.contact_left == 0
        return 0

    cdef void _low_confidence(self, bint accept) noexcept nogil:
        """Low confidence: no accepted estimate for low_conf_cycles, or the shaper's confidence
        below low_conf_below (left again conf_hysteresis above it); the policy acts."""
        cdef bint low
        cdef double conf = self.shaper.confidence
        if accept:
            self.low_conf_count = 0
        else:
            self.low_conf_count += 1
        low = self.low_conf_cycles > 0 and self.low_conf_count >= self.low_conf_cycles
        if accept and conf >= self.low_conf_below:
            self.conf_armed = True
        if self.low_conf_below > 0.0 and self.conf_armed and (
                conf < self.low_conf_below or (
                    self.fallback_active and
                    conf < min(1.0, self.low_conf_below + self.conf_hysteresis))):
            low = True
        if low and not self.fallback_active:
            if self.low_conf_policy == LOWCONF_CDOB:
                self.fallback_active = True
                self.fallbacks += 1
                self.master.kind = KIND_CDOB
            elif self.low_conf_policy == LOWCONF_STOP and not self.stopped:
                self.stopped = True
                self.stop_code = STOP_CONFIDENCE
        elif not low and self.fallback_active and self.low_conf_policy == LOWCONF_CDOB:
            self.fallback_active = False
            if self.safe_start:
                # the Smith takes over again as at the start: once confirmed
                self.start_active = True
                self.confirm_count = 0
            else:
                self.master.kind = KIND_SMITH_ADAPTIVE

    cdef void _safe_start(self, CycleVars* cv, bint ok, double age_s) noexcept nogil:
        """While the CDOB stands in for the Smith (safe start, or after a fallback): the
        shaper follows every accepted delay without its rate limit (the start guess is never
        used), and ``confirm_cycles`` consecutive accepted delays hand over to the Smith
        (bumpless: :class:`MasterSide` ``handover_s``)."""
        if self.start_active and not self.fallback_active:
            if ok:
                self.confirm_count += 1
                self.shaper.value = self.shaper.target
                self.shaper.output = self.shaper.value + age_s
                cv.delay = self.shaper.output
            else:
                self.confirm_count = 0
            if self.confirm_count >= self.confirm_cycles:
                self.start_active = False
                self.master.kind = KIND_SMITH_ADAPTIVE
                self.handovers += 1
                if self.handover_k < 0:
                    self.handover_k = cv.k
        if self.start_active or self.fallback_active:
            self.cdob_cycles += 1

    cdef void _shape(self, CycleVars* cv) noexcept nogil:
        """The delay the master uses: shaped estimate (adaptive) or the fixed delay."""
        cdef bint ok
        if self.adaptive:
            self._low_confidence(cv.accept)
            ok = cv.accept and isfinite(cv.delay)
            # the feedback's age since it arrived is known here without any echo
            cv.delay = self.shaper.update(cv.delay, cv.accept, self.echo_age * self.ts)
            if self.safe_start:
                self._safe_start(cv, ok, self.echo_age * self.ts)
        else:
            if self.estimate:
                self.shaper.update(cv.delay, cv.accept, self.echo_age * self.ts)
            cv.delay = self.fixed_delay

    cdef void _master(self, CycleVars* cv) noexcept nogil:
        """Prediction and PD; the command into the forward delay line."""
        cdef double cmd[2]
        self.master.step(cv.x_fb, cv.v_fb, cv.x_ref, cv.v_ref, cv.delay)
        cmd[0] = self.master.u
        cmd[1] = <double>cv.k
        self.forward.push(cv.k, cv.t, self.inputs[cv.ii, I_FWD], cmd)

    cdef void _actuate(self, CycleVars* cv) noexcept nogil:
        """Robot side: newest command, force for the next period."""
        if self.forward.receive(cv.t):
            self.u_d = self.forward.out[0]
            self.applied_seq = self.forward.out_seq
        cv.f = self.robot.actuate(self.u_d, self.force_limit)

    cdef void _stop(self, int code) noexcept nogil:
        self.stopped = True
        self.stop_code = code

    cdef void _safety(self, CycleVars* cv) noexcept nogil:
        """Limits; a non-finite value is never masked into a force: it stops the run."""
        if not self.stopped:
            if not isfinite(cv.x):
                self._stop(STOP_NONFINITE_POSITION)
            elif not (isfinite(cv.x_ref) and isfinite(cv.v_ref)):
                self._stop(STOP_NONFINITE_REFERENCE)
            elif not (self.master.u_finite and isfinite(self.robot.f_dis)):
                self._stop(STOP_NONFINITE_FORCE)
            elif cv.x < self.min_pos or cv.x > self.max_pos:
                self._stop(STOP_POSITION)
            elif self.following_limit > 0.0 and fabs(cv.x_fb - cv.x_ref) > self.following_limit:
                self._stop(STOP_FOLLOWING)
            elif self.force_limit_cycles > 0:
                if fabs(self.robot.f_prev) >= self.force_limit:
                    self.saturated_cycles += 1
                    if self.saturated_cycles >= self.force_limit_cycles:
                        self._stop(STOP_FORCE)
                else:
                    self.saturated_cycles = 0
        if self.stopped:
            cv.f = 0.0
            self.robot.f_prev = 0.0

    cdef void _record(self, CycleVars* cv) noexcept nogil:
        """One row of the record buffer."""
        cdef double* r = &self.rec[cv.row, 0]
        r[C_T] = cv.t
        r[C_XREF] = cv.x_ref
        r[C_VREF] = cv.v_ref
        r[C_X] = cv.x
        r[C_V] = self.robot.v
        r[C_XFB] = cv.x_fb
        r[C_XPRED] = self.master.x_pred
        r[C_U] = self.master.u
        r[C_UF] = self.master.u_f
        r[C_YF] = self.master.y_f
        r[C_D] = self.master.d_cdob
        r[C_RTT] = cv.rtt_echo
        r[C_RTTEST] = cv.delay if (
            self.adaptive or self.master.kind == KIND_SMITH) else (
                self.shaper.value if self.estimate else NAN)
        r[C_R] = cv.r
        r[C_FAPP] = cv.f
        r[C_FDIS] = self.robot.f_dis
        r[C_FEXT] = cv.f_ext_true
        r[C_FEXTEST] = self.robot.f_ext_est
        r[C_RTTCORR] = cv.rtt_corr
        r[C_RTTECHO] = cv.rtt_echo
        r[C_REASON] = cv.reason
        r[C_FRESH] = 1.0 if cv.fresh else 0.0
        r[C_LATE] = cv.lateness_s
        r[C_FWDAGE] = ((cv.k - self.applied_seq) * self.ts
                       if self.applied_seq >= 0 else NAN)
        r[C_CONF] = self.shaper.confidence if (self.adaptive or self.estimate) else NAN

    cdef inline void _begin(self, CycleVars* cv, double f_ext_true, bint fresh,
                            double lateness_s) noexcept nogil:
        """What every cycle starts from: its index, time, input row, the true external force
        [N], whether the feedback is fresh and the lateness [s]; no estimate yet."""
        cv.k = self.k
        cv.t = cv.k * self.ts
        cv.ii = cv.k & self.mask
        cv.f_ext_true = f_ext_true
        cv.fresh = fresh
        cv.lateness_s = lateness_s
        cv.x_ref = self.inputs[cv.ii, I_XREF]
        cv.v_ref = self.inputs[cv.ii, I_VREF]
        cv.rtt_echo = NAN
        cv.rtt_corr = NAN
        cv.r = NAN
        cv.reason = <double>R_OFF

    cdef double _run_cycle(self, double x, double f_ext_true, bint fresh,
                           double lateness_s) except? -1.0 nogil:
        """The stages of cycle ``self.k`` (its inputs in the table); returns the force [N]."""
        cdef CycleVars cv
        self._begin(&cv, f_ext_true, fresh, lateness_s)
        # the record row k % rows, without a division while the cycles run in order
        if cv.k == self.row_k:
            cv.row = self.row_next
        else:
            cv.row = cv.k % self.rec.shape[0]
        cv.x = x
        self._measure(&cv)
        self._gate(&cv)
        self._shape(&cv)
        self._master(&cv)
        self._actuate(&cv)
        self._safety(&cv)
        self._record(&cv)
        self.k = cv.k + 1
        self.row_k = self.k
        self.row_next = cv.row + 1
        if self.row_next == self.rec.shape[0]:
            self.row_next = 0
        return cv.f

    def cycle(self, double x, double f_ext_true, bint fresh, double lateness_s):
        """Run one cycle at index ``self.k`` for sampled position x [m]; returns force [N]."""
        if self.k >= self.n:
            raise IndexError("cycle beyond the configured duration")
        if self.k >= self.filled:
            self._refill(self.k)
        return self._run_cycle(x, f_ext_true, fresh, lateness_s)

    def remote_cycle(self, bint new, double fb_x, double fb_v, double fb_fext, double echo_seq,
                     double rtt_s, double f_applied, double f_dis, double f_ext_true,
                     bint fresh, double lateness_s):
        """The master node's cycle ``self.k`` over a real link: the robot's newest feedback
        (``new``: delivered this cycle; x [m], v [m/s], f_ext_est [N], the sequence of the
        command it echoes and the round trip rtt_s [s] measured from that echo), then the
        gate, shape, master, safety and record stages of :meth:`cycle`. The robot-side columns
        (x, v, f_applied, f_dis, f_ext_est, f_ext) record the robot's values as received.
        Returns the master's command u [N] (the robot applies it; 0 after a stop)."""
        cdef CycleVars cv
        if self.k >= self.n:
            raise IndexError("cycle beyond the configured duration")
        if self.k >= self.filled:
            self._refill(self.k)
        self._begin(&cv, f_ext_true, fresh, lateness_s)
        cv.row = cv.k % self.rec.shape[0]
        self._receive_remote(&cv, new, fb_x, fb_v, fb_fext, echo_seq, rtt_s)
        cv.x = self.fb_x if isfinite(self.fb_x) else self.x_init
        if new:
            self.robot.v = fb_v
            self.robot.f_ext_est = fb_fext
            self.robot.f_dis = f_dis
            self.robot.f_prev = f_applied
        cv.f = self.robot.f_prev
        self._gate(&cv)
        self._shape(&cv)
        self.master.step(cv.x_fb, cv.v_fb, cv.x_ref, cv.v_ref, cv.delay)
        self._safety(&cv)
        cv.f = self.robot.f_prev
        self._record(&cv)
        self.k = cv.k + 1
        return 0.0 if self.stopped else self.master.u

    cdef int _plant_cycles(self, Plant plant, Py_ssize_t end, double* latched, bint* first,
                           double force_limit, double* f) except -1 nogil:
        """Cycles up to ``end`` (in the input table) or a stop against ``plant``: the direct
        backend's sample, the stages, its command."""
        cdef double x
        while self.k < end:
            if first[0]:
                first[0] = False
            else:
                plant.advance(latched[0])
            x = plant.encoder_position()
            f[0] = self._run_cycle(x, plant.contact_force, True, 0.0)
            if not isfinite(f[0]):
                latched[0] = 0.0
            elif f[0] > force_limit:
                latched[0] = force_limit
            elif f[0] < -force_limit:
                latched[0] = -force_limit
            else:
                latched[0] = f[0]
            if self.stopped:
                break
        return 0

    def run_block(self, Plant plant, Py_ssize_t k_stop, double latched, bint first,
                  double force_limit):
        """Lockstep cycles against the plant kernel, without Python between them, until cycle
        ``k_stop`` (exclusive) or a safety stop: per cycle the direct backend's sample (the
        plant advanced one period under the latched force, except before the first cycle),
        the stages, and its command (non-finite to 0 N, clamped to ``force_limit`` [N]).

        ``latched`` [N] and ``first`` are the backend's state before the block. Returns
        (the last cycle's force [N], the force latched [N] after the block). The GIL is
        released unless the estimator is stepped through Python.
        """
        cdef double f = 0.0
        cdef Py_ssize_t end
        if k_stop > self.n:
            raise IndexError("cycle beyond the configured duration")
        while self.k < k_stop and not self.stopped:
            if self.k >= self.filled:
                self._refill(self.k)
            end = min(k_stop, self.filled)
            if self.estimate and self.est is None and self.cons is None:
                self._plant_cycles(plant, end, &latched, &first, force_limit, &f)
            else:
                with nogil:
                    self._plant_cycles(plant, end, &latched, &first, force_limit, &f)
        return f, latched

    def ncols(self):
        return NCOL

    def skip(self, Py_ssize_t cycles):
        """Advance the cycle index over missed real-time cycles: their rows hold only t."""
        cdef Py_ssize_t k, j, row, _i, hold
        cdef Py_ssize_t stop = min(self.k + cycles, self.n)
        cdef Py_ssize_t m = stop - self.k
        # the robot side sees the gap in its next difference; the master's models advance
        # under the held command; the estimator gets held samples so its lags stay in time
        self.robot.gap += m
        self.master.hold(m)
        # the windows now span the gap: no estimate until they have refilled
        # (the y-window must refill, and the u-window at the lag in use: window + that lag)
        hold = (self.window + <Py_ssize_t>(self.shaper.value / self.ts) + self.pend_len
                + self.gap_margin)
        if hold > self.contact_hold + m:
            hold = self.contact_hold + m
        if self.contact_left < hold:
            self.contact_left = hold
        if self.est is not None:
            for _i in range(m):
                self.est._step(self.master.u_f, self.master.y_f)
        elif self.cons is not None:
            for _i in range(m):
                self.cons._step(self.master.u_f, self.master.y_f)
        elif self.estimate:
            for _i in range(m):
                self.estimator.update(self.master.u_f, self.master.y_f)
        for k in range(self.k, stop):
            row = k % self.rec.shape[0]
            for j in range(<int>NCOL):
                self.rec[row, j] = NAN
            self.rec[row, C_T] = k * self.ts
            self.rec[row, C_FRESH] = 0.0
        self.k = stop
