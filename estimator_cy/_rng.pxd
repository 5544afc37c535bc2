# Seeded random numbers for the kernels (header-only: inline functions, cimport them).
# splitmix64: a 64-bit state advanced per draw; deterministic for a given seed.
from libc.math cimport sqrt, log, cos, M_PI
from libc.stdint cimport uint64_t


cdef inline uint64_t splitmix64(uint64_t* s) noexcept nogil:
    s[0] += <uint64_t>0x9E3779B97F4A7C15
    cdef uint64_t z = s[0]
    z = (z ^ (z >> 30)) * <uint64_t>0xBF58476D1CE4E5B9
    z = (z ^ (z >> 27)) * <uint64_t>0x94D049BB133111EB
    return z ^ (z >> 31)


cdef inline double uniform(uint64_t* s) noexcept nogil:
    """Uniform in (0, 1)."""
    return ((splitmix64(s) >> 11) + 0.5) * (1.0 / 9007199254740992.0)


cdef inline double gauss(uint64_t* s) noexcept nogil:
    """Standard normal (Box-Muller)."""
    cdef double u1 = uniform(s)
    cdef double u2 = uniform(s)
    return sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2)
