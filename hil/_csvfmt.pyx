# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Fast CSV (and JSON message) formatting of float blocks (the recorder writes every cycle's row).

Numbers are written with 9 significant digits (relative error below 5e-9), in plain decimal
notation for magnitudes in [1e-5, 1e9) and in scientific notation otherwise (``1.5e-7``,
``2e12``: no ``+``, no zero padding of the exponent); trailing zeros are trimmed; ``-0.0`` is
``0``. NaN and inf are written as empty fields.

The digits: with ``e = floor(log10(|v|))`` (libm's log10) the 9-digit mantissa is
``m = (int64)(|v| * 10^(8 - e) + 0.5)`` in double arithmetic (``e`` moved by one where ``m``
falls outside [1e8, 1e9)), the powers of ten exact up to 1e22 and built by repeated
multiplication or division by 10 beyond. That is what this module has always written, so
recordings stay byte for byte comparable; it agrees with glibc's ``"%.9g"`` digits except
where ``|v| * 10^(8 - e)`` is within rounding of a half (``"%.9g"`` rounds the exact binary
value). Magnitudes below about 1e-300 (where 10^(8 - e) overflows) take glibc's correctly
rounded ``"%.8e"`` digits instead.

Speed (a few ns a value): ``e`` comes from the binary exponent and a table of powers of ten,
libm's log10 only within 1e-10 (relative) of a power of ten, where the two could disagree
(for the power itself, 1.0, 0.001, ..., its result is tabled);
the powers ``10^(8 - e)`` from one table; the digits two at a time from a 200-byte table.
"""
from libc.math cimport isfinite, floor, log10, INFINITY
from libc.stdint cimport int64_t, uint64_t, uint32_t, uint16_t
from libc.string cimport memcpy
from libc.stdio cimport snprintf
import numpy as np


cdef enum:
    # powers of ten 10^n kept for n in [P_LO, P_HI)
    P_LO = -340
    P_HI = 340
    # binary-exponent range of the fast exponent (normal doubles well inside the table)
    FAST_MIN = -990
    FAST_MAX = 990
    #: bytes a value may write (it keeps at most 16: sign, 9 digits, point, 5 leading zeros or
    #: an exponent; the rest is scratch of the fixed-size copies)
    VALUE_BYTES = 24

# 10^n as the mantissa product uses it: 10.0 ** n for n in [-20, 20) (exact for n >= 0),
# 1.0 multiplied (n > 0) or divided (n < 0) by 10.0 |n| times beyond (inexact past 1e22)
cdef double[P_HI - P_LO] _P10
# 10^k as the nearest double (the decade bounds of the fast exponent), and each decade's
# interior [10^k (1 + 1e-10), 10^(k+1) (1 - 1e-10)] where floor(log10(v)) is surely k
cdef double[P_HI - P_LO] _DEC
cdef double[P_HI - P_LO] _DEC_LO
cdef double[P_HI - P_LO] _DEC_HI
# floor(log10(_DEC[k])) as libm gives it (k, or one less where the double is below 10^k):
# exact powers are common (1.0, 0.1, 0.001) and fall in no decade's interior
cdef int[P_HI - P_LO] _DEC_E
# "00" .. "99", and the trailing zeros of each pair (1 for 10, 20, ..; 0 otherwise but 00)
cdef char[200] _PAIRS
# the same pairs as 16-bit words (the two bytes in memory order)
cdef uint16_t[100] _PAIRS16
cdef Py_ssize_t[100] _TZ
# "0." and zeros: the start of 0.0000ddddddddd (8 bytes stored, 2 to 6 kept)
cdef uint64_t _ZEROS8


cdef void _init_tables():
    cdef int n
    cdef double r = 1.0
    for n in range(P_LO, P_HI):
        if -20 <= n < 20:
            _P10[n - P_LO] = 10.0 ** n
        _DEC[n - P_LO] = float(f"1e{n}")
    for n in range(1, P_HI):
        r *= 10.0
        if n >= 20:
            _P10[n - P_LO] = r
    r = 1.0
    for n in range(1, -P_LO + 1):
        r /= 10.0
        if n > 20:
            _P10[-n - P_LO] = r
    for n in range(P_LO, P_HI):
        _DEC_E[n - P_LO] = (<int>floor(log10(_DEC[n - P_LO])) if 0.0 < _DEC[n - P_LO] < INFINITY
                            else n)
    for n in range(P_LO, P_HI - 1):
        _DEC_LO[n - P_LO] = _DEC[n - P_LO] * (1.0 + 1e-10)
        _DEC_HI[n - P_LO] = _DEC[n + 1 - P_LO] * (1.0 - 1e-10)
    _DEC_LO[P_HI - 1 - P_LO] = 1.0
    _DEC_HI[P_HI - 1 - P_LO] = 0.0
    for n in range(100):
        _PAIRS[2 * n] = <char>(48 + n // 10)
        _PAIRS[2 * n + 1] = <char>(48 + n % 10)
        memcpy(&_PAIRS16[n], &_PAIRS[2 * n], 2)
        _TZ[n] = 2 if n == 0 else (1 if n % 10 == 0 else 0)
    memcpy(&_ZEROS8, b"0.000000", 8)


_init_tables()


cdef inline double _p10(int n) noexcept nogil:
    return _P10[n - P_LO]


cdef inline int _decade(double v) noexcept nogil:
    """floor(log10(v)) for finite v > 0, exactly as libm's log10 gives it."""
    cdef uint64_t bits
    cdef int e2, k
    memcpy(&bits, &v, 8)
    e2 = <int>((bits >> 52) & 0x7FF) - 1023
    if FAST_MIN < e2 < FAST_MAX:
        # floor(e2 log10(2)) (exact for |e2| < 1650): k or k + 1 is the decade
        k = <int>((<int64_t>e2 * 78913) >> 18)
        if v >= _DEC[k + 1 - P_LO]:
            k += 1
        if _DEC_LO[k - P_LO] <= v <= _DEC_HI[k - P_LO]:
            return k
        if v == _DEC[k - P_LO]:
            return _DEC_E[k - P_LO]
    return <int>floor(log10(v))


cdef inline Py_ssize_t _digits9(uint32_t m, char* d0, uint64_t* low) noexcept nogil:
    """The 9 digits of m in [1e8, 1e9): the first as a character into d0, the other 8 as the
    8 bytes of low (in memory order; composed in a register, not through memory, so the
    stores that follow never wait on narrower ones). Returns how many digits remain once
    trailing zeros are trimmed (1 to 9)."""
    cdef uint32_t hi = m // 100000000
    cdef uint32_t r = m - hi * 100000000
    cdef uint32_t a = r // 10000
    cdef uint32_t b = r - a * 10000
    cdef uint32_t a1 = a // 100, b1 = b // 100
    cdef uint32_t a2 = a - a1 * 100, b2 = b - b1 * 100
    d0[0] = <char>(48 + hi)
    low[0] = (<uint64_t>_PAIRS16[a1] | (<uint64_t>_PAIRS16[a2] << 16)
              | (<uint64_t>_PAIRS16[b1] << 32) | (<uint64_t>_PAIRS16[b2] << 48))
    if b2 != 0:
        return 9 - _TZ[b2]
    if b1 != 0:
        return 7 - _TZ[b1]
    if a2 != 0:
        return 5 - _TZ[a2]
    if a1 != 0:
        return 3 - _TZ[a1]
    return 1


cdef inline void _put8(char* buf, uint64_t w) noexcept nogil:
    memcpy(buf, &w, 8)


cdef Py_ssize_t _put_exponent(char* buf, int e) noexcept nogil:
    """'e', '-' when negative, then 1 to 3 digits."""
    cdef Py_ssize_t pos = 1
    buf[0] = 101
    if e < 0:
        buf[1] = 45
        pos = 2
        e = -e
    if e >= 100:
        buf[pos] = <char>(48 + e // 100)
        e = e % 100
        memcpy(buf + pos + 1, &_PAIRS[2 * e], 2)
        return pos + 3
    if e >= 10:
        memcpy(buf + pos, &_PAIRS[2 * e], 2)
        return pos + 2
    buf[pos] = <char>(48 + e)
    return pos + 1


cdef Py_ssize_t _tiny(char* buf, double v) noexcept nogil:
    """v > 0 below about 1e-300 (10^(8 - e) overflows): glibc's correctly rounded digits."""
    cdef char tmp[32]
    cdef char d[9]
    cdef Py_ssize_t nd, pos
    cdef int e = 0, i = 12, sign = 1
    # "d.dddddddde-XXX"
    snprintf(tmp, 32, "%.8e", v)
    d[0] = tmp[0]
    memcpy(d + 1, tmp + 2, 8)
    if tmp[11] == 45:
        sign = -1
    while tmp[i] != 0:
        e = e * 10 + (tmp[i] - 48)
        i += 1
    nd = 9
    while nd > 1 and d[nd - 1] == 48:
        nd -= 1
    buf[0] = d[0]
    pos = 1
    if nd > 1:
        buf[1] = 46
        memcpy(buf + 2, d + 1, nd - 1)
        pos = nd + 1
    return pos + _put_exponent(buf + pos, sign * e)


cdef Py_ssize_t format_double(char* buf, double v) noexcept nogil:
    """Write finite v with 9 significant digits into buf (room for VALUE_BYTES); returns the
    number of bytes."""
    cdef Py_ssize_t pos = 0, nd, intd, z
    cdef int e
    cdef int64_t m
    cdef char d0
    cdef uint64_t low
    cdef double s
    if v == 0.0:
        buf[0] = 48
        return 1
    if v < 0.0:
        buf[0] = 45
        pos = 1
        v = -v
    e = _decade(v)
    s = v * _p10(8 - e) + 0.5
    if not (s < 9e18):
        return pos + _tiny(buf + pos, v)  # 10^(8 - e) overflowed
    if s >= 1e9:
        e += 1
        s = v * _p10(8 - e) + 0.5
    elif s < 1e8:
        e -= 1
        s = v * _p10(8 - e) + 0.5
    if not (s < 9e18):
        return pos + _tiny(buf + pos, v)  # 10^(8 - e) overflowed
    m = <int64_t>s
    if m >= 1000000000:
        m = m % 1000000000  # (never seen) nine digits, as the digit loop always took them
    nd = _digits9(<uint32_t>m, &d0, &low)
    # 8-byte stores: bytes past the value are scratch (overwritten by what follows)
    if -5 <= e < 9:
        if e >= 0:
            intd = e + 1
            buf[pos] = d0
            _put8(buf + pos + 1, low)
            if nd > intd:
                buf[pos + intd] = 46
                _put8(buf + pos + intd + 1, low >> (8 * (intd - 1)))
                return pos + nd + 1
            return pos + intd
        # 0.[zeros]digits: -e - 1 zeros (0 to 4)
        z = -e - 1
        _put8(buf + pos, _ZEROS8)
        buf[pos + 2 + z] = d0
        _put8(buf + pos + 3 + z, low)
        return pos + 2 + z + nd
    buf[pos] = d0
    buf[pos + 1] = 46
    _put8(buf + pos + 2, low)
    pos += nd + 1 if nd > 1 else 1
    return pos + _put_exponent(buf + pos, e)


def format_value(double v):
    """One value as the recorder writes it (for tests)."""
    cdef char buf[VALUE_BYTES + 8]
    if not isfinite(v):
        return ""
    n = format_double(buf, v)
    return buf[:n].decode()


cdef Py_ssize_t _format_block(char* buf, const double* data, Py_ssize_t stride,
                              Py_ssize_t nrows, const Py_ssize_t* cols,
                              Py_ssize_t ncols) noexcept nogil:
    """Rows of ``data`` (``stride`` doubles apart), columns ``cols``, as CSV lines into buf."""
    cdef Py_ssize_t pos = 0, i, j
    cdef double v
    cdef const double* row
    for i in range(nrows):
        row = data + i * stride
        for j in range(ncols):
            v = row[cols[j]]
            if isfinite(v):
                pos += format_double(buf + pos, v)
            buf[pos] = 44
            pos += 1
        buf[pos - 1] = 10
    return pos


cdef Py_ssize_t _into(bytearray out, const double[:, ::1] block, Py_ssize_t start,
                      Py_ssize_t stop, const Py_ssize_t* cols, Py_ssize_t ncols) except -1:
    """Rows start:stop, columns cols, as CSV lines at the start of ``out`` (grown when too
    small); returns the number of bytes."""
    cdef Py_ssize_t nrows = stop - start, need, n
    cdef unsigned char[::1] view
    cdef char* buf
    cdef const double* data
    if nrows <= 0 or ncols <= 0:
        return 0
    if start < 0 or stop > block.shape[0]:
        raise IndexError(f"rows {start}:{stop} outside the block's {block.shape[0]} rows")
    need = nrows * ncols * (VALUE_BYTES + 1) + VALUE_BYTES
    if len(out) < need:
        out.extend(bytes(need - len(out)))
    # the buffer exported while it is written without the GIL: it cannot be resized meanwhile
    view = out
    buf = <char*>&view[0]
    data = &block[start, 0]
    with nogil:
        n = _format_block(buf, data, block.shape[1], nrows, cols, ncols)
    return n


def format_into(bytearray out, const double[:, ::1] block, Py_ssize_t start, Py_ssize_t stop,
                const Py_ssize_t[::1] columns):
    """Rows ``start:stop``, the columns ``columns`` (an intp array of indices, in that order),
    as CSV lines at the start of ``out`` (grown when too small: a buffer reused block after
    block); returns the number of bytes written. NaN/inf become empty fields."""
    cdef Py_ssize_t j
    for j in range(columns.shape[0]):
        if not 0 <= columns[j] < block.shape[1]:
            raise IndexError(f"column {columns[j]} outside the block's {block.shape[1]} columns")
    if columns.shape[0] == 0:
        return 0
    return _into(out, block, start, stop, &columns[0], columns.shape[0])


def format_rows(const double[:, ::1] block, Py_ssize_t start, Py_ssize_t stop, Py_ssize_t ncols):
    """Rows ``start:stop`` (first ``ncols`` columns) as CSV bytes; NaN/inf become empty fields."""
    if ncols > block.shape[1]:
        raise ValueError("ncols exceeds the block width")
    return format_columns(block, start, stop, range(ncols))


def format_columns(const double[:, ::1] block, Py_ssize_t start, Py_ssize_t stop, columns):
    """Rows ``start:stop``, the columns ``columns`` (indices, in that order), as CSV bytes:
    the bytes :func:`format_rows` gives for those columns gathered into a block of their own."""
    cdef bytearray out = bytearray()
    cdef Py_ssize_t n = format_into(out, block, start, stop,
                                    np.asarray(columns, dtype=np.intp).reshape(-1))
    return bytes(memoryview(out)[:n])


def json_messages(const double[:, ::1] block, Py_ssize_t start, Py_ssize_t stop,
                  const Py_ssize_t[::1] columns, list keys):
    """Rows ``start:stop``, the columns ``columns`` (intp indices), as a list of JSON objects
    (bytes) ``{"k0":v0,...}`` with the names ``keys``: the values as the CSV writes them (9
    significant digits, valid JSON numbers), NaN/inf as ``null`` (JSON has neither)."""
    cdef Py_ssize_t ncol = columns.shape[0], i, j, n, klen, cap = 2
    if len(keys) != ncol:
        raise ValueError(f"{len(keys)} keys for {ncol} columns")
    for j in range(ncol):
        if not 0 <= columns[j] < block.shape[1]:
            raise IndexError(f"column {columns[j]} outside the block's {block.shape[1]} columns")
    if not 0 <= start <= stop <= block.shape[0]:
        raise IndexError(f"rows {start}:{stop} outside the block's {block.shape[0]} rows")
    # the key prefixes '{"k0":' and ',"kj":', made once
    cdef bytes joined = b"".join([(("{" if j == 0 else ",") + '"' + str(keys[j]) + '":').encode()
                                  for j in range(ncol)])
    cdef Py_ssize_t[::1] ends = np.cumsum([len(str(k)) + 4 for k in keys], dtype=np.intp) \
        if ncol else np.zeros(0, dtype=np.intp)
    cap += len(joined) + ncol * VALUE_BYTES
    cdef bytearray scratch = bytearray(cap)
    cdef unsigned char[::1] sview = scratch
    cdef char* buf = <char*>&sview[0]
    cdef const char* keytext = joined
    cdef list out = []
    cdef double v
    cdef Py_ssize_t k0
    for i in range(start, stop):
        n = 0
        k0 = 0
        for j in range(ncol):
            klen = ends[j] - k0
            memcpy(buf + n, keytext + k0, klen)
            n += klen
            k0 = ends[j]
            v = block[i, columns[j]]
            if isfinite(v):
                n += format_double(buf + n, v)
            else:
                memcpy(buf + n, b"null", 4)
                n += 4
        buf[n] = 125  # '}'
        n += 1
        out.append(buf[:n])
    return out
