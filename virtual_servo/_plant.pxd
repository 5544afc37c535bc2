# The plant kernel, declared for cimport (hil._cycle's lockstep fast path steps it without Python).
from libc.stdint cimport uint64_t


cdef class Plant:
    cdef public double ts, mass, viscous, coulomb, coulomb_velocity
    cdef public double bias_force, ripple_force, ripple_period, ripple_phase
    cdef public double force_limit, encoder_resolution, force_noise_std
    cdef public bint contact_enabled
    cdef public double contact_position, contact_stiffness, contact_damping
    cdef public int contact_side, substeps
    # the contact's profile in time: a moving surface (path, sine), a stiffness change
    cdef public double contact_velocity, contact_position0, contact_stiffness0
    cdef public double motion_amplitude, motion_frequency, motion_phase
    cdef public double stiffness_after, stiffness_change_t, stiffness_ramp
    cdef public bint contact_profile, stiffness_changes
    cdef double[::1] _path_t
    cdef double[::1] _path_x
    cdef Py_ssize_t _path_n, _path_i
    cdef public long long periods
    cdef public double x, v, t
    cdef public double applied_force, contact_force, bias_now, friction_now
    cdef public bint saturated
    cdef uint64_t _rng
    cdef uint64_t _seed
    cdef double _x0, _v0
    # the last sine of the bias ripple and the last sub-step decay factor, with their arguments
    cdef double _sin_arg, _sin_val, _exp_arg, _exp_val

    cdef double _bias(self, double x) noexcept nogil
    cdef double _contact(self, double x, double v) noexcept nogil
    cdef void _contact_at_period(self) noexcept nogil
    cdef void advance(self, double force_cmd) noexcept nogil
    cdef double encoder_position(self) noexcept nogil
    cpdef void step(self, double force_cmd)
    cpdef double measured_position(self)
