# cython: language_level=3, boundscheck=False, wraparound=False, cdivision=True
"""Fast CSV formatting of float blocks (the recorder writes every cycle's row)."""
from libc.stdio cimport snprintf
from libc.math cimport isfinite
from cpython.bytes cimport PyBytes_FromStringAndSize
from libc.stdlib cimport malloc, free


def format_rows(const double[:, ::1] block, Py_ssize_t start, Py_ssize_t stop, Py_ssize_t ncols,
                int digits=10):
    """Rows ``start:stop`` (first ``ncols`` columns) as CSV bytes; NaN/inf become empty fields."""
    cdef Py_ssize_t nrows = stop - start
    cdef Py_ssize_t cap = nrows * ncols * 26 + 16
    cdef char* buf
    cdef Py_ssize_t pos = 0, i, j
    cdef double v
    if nrows <= 0:
        return b""
    if ncols > block.shape[1]:
        raise ValueError("ncols exceeds the block width")
    buf = <char*>malloc(cap)
    if buf == NULL:
        raise MemoryError()
    try:
        with nogil:
            for i in range(start, stop):
                for j in range(ncols):
                    v = block[i, j]
                    if isfinite(v):
                        pos += snprintf(buf + pos, 26, "%.*g", digits, v)
                    if j + 1 < ncols:
                        buf[pos] = 44
                        pos += 1
                buf[pos] = 10
                pos += 1
        return PyBytes_FromStringAndSize(buf, pos)
    finally:
        free(buf)
