# The compiled delay estimator, declared for cimport (hil._cycle calls its nogil step directly).

cdef enum EstimatorReason:
    # gate reasons, in the order of estimator_cy.reference.REASONS
    R_OK = 0
    R_WARMING = 1
    R_FLAT = 2
    R_WEAK = 3
    R_AMBIGUOUS = 4
    R_NON_FINITE = 5
    R_COUNT = 6


cdef class DelayEstimator:
    cdef readonly Py_ssize_t window, min_lag, max_lag, decimation
    cdef readonly Py_ssize_t ambiguity_min_separation, recompute_every
    cdef readonly double min_variance, min_peak, ambiguity
    cdef readonly Py_ssize_t track_radius, track_switch
    cdef readonly double track_margin, track_min_peak, track_ratio
    cdef Py_ssize_t _trk, _far, _far_at, _idle, _expire
    cdef Py_ssize_t L, NU, NY, M, nblk
    cdef double* ubuf
    cdef double* ybuf
    cdef double* ringA
    cdef double* ringB
    cdef double* ringS
    cdef double* C
    cdef double* raw
    cdef double* bmax
    cdef Py_ssize_t pu, py, pr
    cdef long long k, last_bad_u, last_bad_y
    cdef bint off_u_set, off_y_set
    cdef double off_u, off_y, Su0, Suu0, Sy, Syy, var_thr
    cdef Py_ssize_t ccount, jc, wcount
    cdef double _lag, _rmax, _isdy
    cdef int _reason
    cdef Py_ssize_t _peak
    cdef bint _corr_ok

    cdef void _ring_set(self, Py_ssize_t depth, double s, double ss) noexcept nogil
    cdef void _shift(self, double a, double b) noexcept nogil
    cdef void _maintain(self) noexcept nogil
    cdef void _finish(self, Py_ssize_t jb, double best) noexcept nogil
    cdef void _accept_track(self, Py_ssize_t j) noexcept nogil
    cdef double _offset(self, Py_ssize_t j, double isdy) noexcept nogil
    cdef Py_ssize_t _local_peak(self, double rmax, double isdy) noexcept nogil
    cdef void _set(self, int reason, double lag, double rmax, Py_ssize_t peak) noexcept nogil
    cdef bint _ambiguous(self, Py_ssize_t jb, double rmax, double isdy) noexcept nogil
    cdef double _step(self, double u, double y) noexcept nogil
    cdef void _release_track(self) noexcept nogil


cdef class ConsensusEstimator:
    cdef readonly DelayEstimator primary, secondary
    cdef readonly double tol
    cdef readonly Py_ssize_t persist, sub
    cdef double _lag, _last, _cand, _b, _su, _sy
    cdef Py_ssize_t _count, _n
    cdef int _reason

    cdef void _clear(self) noexcept
    cdef double _step(self, double u, double y) noexcept nogil
    cdef void _release_track(self) noexcept nogil
