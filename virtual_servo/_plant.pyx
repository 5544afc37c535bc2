# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Linear servo motor plant: the physics behind the virtual servo (compiled kernel).

State and parameters are SI: metres, seconds, kilograms, newtons. One call to :meth:`step` advances
one control period ``ts`` in ``substeps`` sub-steps, holding the commanded force over the period.
Within a sub-step the linear part (mass and viscous friction under a constant force) is integrated
exactly; the nonlinear forces (magnet bias ripple, Coulomb friction, contact) are held at their
value at the start of the sub-step.
"""
from libc.math cimport sin, exp, fabs, floor, M_PI, isfinite, NAN, signbit
from libc.stdint cimport uint64_t, int64_t
from estimator_cy._rng cimport gauss


cdef class Plant:
    """Linear motor with friction, magnet bias force, force limit, contact object and encoder.

    Forces act along +x. The contact object is a one-sided spring-damper whose surface is at
    ``contact_position_m``; ``contact_side`` +1 means it resists motion beyond the surface in +x,
    -1 in -x. It only pushes, never pulls.
    """
    # attributes and C methods: declared in _plant.pxd

    def __cinit__(self):
        # nothing kept yet (whatever path makes the object)
        self._sin_arg = NAN
        self._exp_arg = NAN

    def __init__(self, double ts, double mass, *, double viscous=0.0, double coulomb=0.0,
                 double coulomb_velocity=1e-4, double bias_force=0.0, double ripple_force=0.0,
                 double ripple_period=0.01, double ripple_phase=0.0, double force_limit=1e9,
                 double encoder_resolution=0.0, double force_noise_std=0.0, int substeps=1,
                 bint contact_enabled=False, double contact_position=0.0,
                 double contact_stiffness=0.0, double contact_damping=0.0, int contact_side=1,
                 double x0=0.0, double v0=0.0, unsigned long long seed=0):
        if not (ts > 0.0):
            raise ValueError(f"ts must be > 0 s, got {ts}")
        if not (mass > 0.0):
            raise ValueError(f"mass must be > 0 kg, got {mass}")
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if contact_side not in (-1, 1):
            raise ValueError(f"contact_side must be +1 or -1, got {contact_side}")
        if ripple_period <= 0.0:
            raise ValueError(f"ripple_period must be > 0 m, got {ripple_period}")
        self.ts = ts
        self.mass = mass
        self.viscous = viscous
        self.coulomb = coulomb
        self.coulomb_velocity = coulomb_velocity
        self.bias_force = bias_force
        self.ripple_force = ripple_force
        self.ripple_period = ripple_period
        self.ripple_phase = ripple_phase
        self.force_limit = force_limit
        self.encoder_resolution = encoder_resolution
        self.force_noise_std = force_noise_std
        self.substeps = substeps
        self.contact_enabled = contact_enabled
        self.contact_position = contact_position
        self.contact_stiffness = contact_stiffness
        self.contact_damping = contact_damping
        self.contact_side = contact_side
        self._x0 = x0
        self._v0 = v0
        self._seed = seed
        self.reset()

    def reset(self):
        """Back to the initial position and velocity, time 0, noise generator re-seeded."""
        self.x = self._x0
        self.v = self._v0
        self.t = 0.0
        self.applied_force = 0.0
        self.saturated = False
        self._rng = self._seed * <uint64_t>0x2545F4914F6CDD1D + <uint64_t>1
        self._sin_arg = NAN
        self._exp_arg = NAN
        # the forces at the initial state (a plant may start inside the contact object)
        self.bias_now = self._bias(self.x)
        self.contact_force = self._contact(self.x, self.v)
        self.friction_now = -self.viscous * self.v
        if self.coulomb != 0.0:
            self.friction_now -= self.coulomb * self.v / (fabs(self.v) + self.coulomb_velocity)

    cdef inline double _bias(self, double x) noexcept nogil:
        # the last sine is kept: a period's first sub-step is at the position where the last
        # period ended (bias_now), so one sine in five is not computed twice (same values)
        cdef double arg = 2.0 * M_PI * x / self.ripple_period + self.ripple_phase
        if arg != self._sin_arg or signbit(arg) != signbit(self._sin_arg):  # sin(-0) is -0
            self._sin_arg = arg
            self._sin_val = sin(arg)
        return self.bias_force + self.ripple_force * self._sin_val

    cdef inline double _contact(self, double x, double v) noexcept nogil:
        cdef double pen, f
        if not self.contact_enabled:
            return 0.0
        pen = (x - self.contact_position) * self.contact_side
        if pen <= 0.0:
            return 0.0
        f = self.contact_stiffness * pen + self.contact_damping * v * self.contact_side
        if f < 0.0:
            f = 0.0
        return -self.contact_side * f

    cpdef void step(self, double force_cmd):
        """Advance one period ``ts`` with the commanded motor force ``force_cmd`` [N]."""
        self.advance(force_cmd)

    def step_many(self, const double[::1] forces):
        """Advance one period ``ts`` per element of ``forces`` [N], as :meth:`step` each
        (compiled, without the GIL: replays and timing of the plant alone)."""
        cdef Py_ssize_t i
        with nogil:
            for i in range(forces.shape[0]):
                self.advance(forces[i])

    cdef void advance(self, double force_cmd) noexcept nogil:
        cdef double f = force_cmd
        cdef double h = self.ts / self.substeps
        cdef double m = self.mass, b = self.viscous
        cdef double noise = 0.0, fc, fb, ff, ftot, e, vinf
        cdef int _k
        if not isfinite(f):
            f = 0.0
        self.saturated = fabs(f) > self.force_limit
        if f > self.force_limit:
            f = self.force_limit
        elif f < -self.force_limit:
            f = -self.force_limit
        self.applied_force = f
        if self.force_noise_std > 0.0:
            noise = self.force_noise_std * gauss(&self._rng)
        if b > 0.0:
            # the same every sub-step, and every period while b, h, m stay (kept)
            e = -b * h / m
            if e != self._exp_arg:
                self._exp_arg = e
                self._exp_val = exp(e)
            e = self._exp_val
        for _k in range(self.substeps):
            fb = self._bias(self.x)
            fc = self._contact(self.x, self.v)
            ff = 0.0
            if self.coulomb != 0.0:
                ff = -self.coulomb * self.v / (fabs(self.v) + self.coulomb_velocity)
            ftot = f + fb + fc + ff + noise
            if b > 0.0:
                vinf = ftot / b
                self.x += vinf * h + (self.v - vinf) * (m / b) * (1.0 - e)
                self.v = vinf + (self.v - vinf) * e
            else:
                self.x += self.v * h + 0.5 * ftot / m * h * h
                self.v += ftot / m * h
        self.t += self.ts
        self.bias_now = self._bias(self.x)
        self.contact_force = self._contact(self.x, self.v)
        self.friction_now = -b * self.v
        if self.coulomb != 0.0:
            self.friction_now -= self.coulomb * self.v / (fabs(self.v) + self.coulomb_velocity)

    @property
    def encoder_counts(self):
        """Encoder reading [counts] (position rounded to the resolution); 0 if no resolution set."""
        if self.encoder_resolution <= 0.0:
            return 0
        return <int64_t>floor(self.x / self.encoder_resolution + 0.5)

    cpdef double measured_position(self):
        """Encoder position [m]: the true position quantised to ``encoder_resolution``."""
        return self.encoder_position()

    cdef double encoder_position(self) noexcept nogil:
        if self.encoder_resolution <= 0.0:
            return self.x
        return floor(self.x / self.encoder_resolution + 0.5) * self.encoder_resolution
