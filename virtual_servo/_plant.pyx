# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Linear servo motor plant: the physics behind the virtual servo (compiled kernel).

State and parameters are SI: metres, seconds, kilograms, newtons. One call to :meth:`step` advances
one control period ``ts`` in ``substeps`` sub-steps, holding the commanded force over the period.
Within a sub-step the linear part (mass and viscous friction under a constant force) is integrated
exactly; the nonlinear forces (magnet bias ripple, Coulomb friction, contact) are held at their
value at the start of the sub-step.
"""
from libc.math cimport sin, cos, exp, fabs, floor, M_PI, isfinite, NAN, signbit
from libc.stdint cimport uint64_t, int64_t
from estimator_cy._rng cimport gauss
import numpy as np


cdef class Plant:
    """Linear motor with friction, magnet bias force, force limit, contact object and encoder.

    Forces act along +x. The contact object is a one-sided spring-damper whose surface is at
    ``contact_position_m``; ``contact_side`` +1 means it resists motion beyond the surface in +x,
    -1 in -x. It only pushes, never pulls.

    The contact may change in time, evaluated once per period at t = periods x ts and held
    over the period: a moving surface (``contact_path``: (t [s], position [m]) points,
    piecewise linear from (0, ``contact_position``), held after the last; plus
    ``motion_amplitude`` [m] x sin(2 pi ``motion_frequency`` [Hz] t + ``motion_phase`` [rad])),
    whose velocity enters the damper (it acts on the velocity relative to the surface), and a
    stiffness that changes from ``contact_stiffness`` to ``stiffness_after`` [N/m] at
    ``stiffness_change_t`` [s], linearly over ``stiffness_ramp`` [s] (a step when 0).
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
                 double x0=0.0, double v0=0.0, unsigned long long seed=0, contact_path=(),
                 double motion_amplitude=0.0, double motion_frequency=0.0,
                 double motion_phase=0.0, stiffness_after=None, double stiffness_change_t=0.0,
                 double stiffness_ramp=0.0):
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
        self.contact_position0 = contact_position
        self.contact_stiffness0 = contact_stiffness
        path = np.asarray(contact_path, dtype=float).reshape(-1, 2)
        if path.shape[0] and (np.diff(path[:, 0]) < 0).any() or (path[:, 0] < 0).any():
            raise ValueError("contact_path: the times must be >= 0 s and must not decrease")
        self._path_t = np.ascontiguousarray(path[:, 0]) if path.shape[0] else np.zeros(1)
        self._path_x = np.ascontiguousarray(path[:, 1]) if path.shape[0] else np.zeros(1)
        self._path_n = path.shape[0]
        self.motion_amplitude = motion_amplitude
        self.motion_frequency = motion_frequency
        self.motion_phase = motion_phase
        self.stiffness_changes = stiffness_after is not None
        self.stiffness_after = contact_stiffness if stiffness_after is None else stiffness_after
        self.stiffness_change_t = stiffness_change_t
        self.stiffness_ramp = stiffness_ramp
        self.contact_profile = (self._path_n > 0 or motion_amplitude != 0.0
                                or self.stiffness_changes)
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
        self.periods = 0
        self._path_i = 0
        self.contact_velocity = 0.0
        if self.contact_profile:
            self._contact_at_period()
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
        f = self.contact_stiffness * pen + self.contact_damping * (
            v - self.contact_velocity) * self.contact_side
        if f < 0.0:
            f = 0.0
        return -self.contact_side * f

    cdef void _contact_at_period(self) noexcept nogil:
        """The surface position [m], velocity [m/s] and stiffness [N/m] at t = periods ts."""
        cdef double t = self.periods * self.ts
        cdef double x = self.contact_position0, vel = 0.0, t0, x0, t1, x1, w
        cdef Py_ssize_t i, n = self._path_n
        if n > 0:
            # t only rises between resets: a cursor instead of a search
            while self._path_i < n and self._path_t[self._path_i] <= t:
                self._path_i += 1
            i = self._path_i
            if i >= n:
                x = self._path_x[n - 1]
            else:
                t0 = self._path_t[i - 1] if i > 0 else 0.0
                x0 = self._path_x[i - 1] if i > 0 else self.contact_position0
                t1 = self._path_t[i]
                x1 = self._path_x[i]
                if t1 <= t0:
                    x = x1
                else:
                    vel = (x1 - x0) / (t1 - t0)
                    x = x0 + vel * (t - t0)
        if self.motion_amplitude != 0.0:
            w = 2.0 * M_PI * self.motion_frequency
            x += self.motion_amplitude * sin(w * t + self.motion_phase)
            vel += self.motion_amplitude * w * cos(w * t + self.motion_phase)
        self.contact_position = x
        self.contact_velocity = vel
        if self.stiffness_changes:
            if t < self.stiffness_change_t:
                self.contact_stiffness = self.contact_stiffness0
            elif self.stiffness_ramp <= 0.0 or t >= self.stiffness_change_t + self.stiffness_ramp:
                self.contact_stiffness = self.stiffness_after
            else:
                self.contact_stiffness = self.contact_stiffness0 + (
                    self.stiffness_after - self.contact_stiffness0) * (
                        t - self.stiffness_change_t) / self.stiffness_ramp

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
        self.periods += 1
        if self.contact_profile:
            self._contact_at_period()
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
