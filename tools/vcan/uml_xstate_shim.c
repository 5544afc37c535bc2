/*
 * uml_xstate_shim.c - LD_PRELOAD fix for user-mode-linux on hosts whose x86
 * xstate is larger than the buffer UML was built with (e.g. CPUs with AMX).
 *
 * UML saves/restores its guest processes' FPU state with
 *   ptrace(PTRACE_GETREGSET / PTRACE_SETREGSET, pid, NT_X86_XSTATE, &iov)
 * using a fixed-size buffer (FP_SIZE, 2696 bytes in Debian's 6.1 build).
 * The host kernel truncates GETREGSET to that size, but SETREGSET insists on
 * a whole standard-format XSAVE image (count == fpu_user_cfg.max_size) and
 * fails with EFAULT otherwise, and UML panics at the first exec:
 *   "userspace - ptrace set fp regs failed, errno = 14".
 *
 * This library wraps ptrace() and, for NT_X86_XSTATE requests smaller than
 * the host's full xstate size, goes through a private full-size buffer:
 *   GETREGSET: read the full state, copy the first iov_len bytes back and
 *              report min(iov_len, real size), like a plain truncating read.
 *   SETREGSET: read the current full state of the tracee, overlay the
 *              caller's bytes over its start, then write the full image.
 *              The XSAVE header's XSTATE_BV is merged per component: bits of
 *              components lying wholly inside the caller's bytes come from
 *              the caller, bits of components beyond it keep the tracee's
 *              current value (their data is the tracee's current data).
 *              Components cut by the caller's length (none on real layouts)
 *              are treated as "beyond" so no half-overwritten state is set.
 * Everything else is passed straight to the real ptrace.
 *
 * Build: gcc -O2 -shared -fPIC -o uml_xstate_shim.so uml_xstate_shim.c -ldl
 * Use:   LD_PRELOAD=/path/uml_xstate_shim.so linux.uml ...
 * Debug: UML_XSTATE_SHIM_DEBUG=1 prints one line to stderr on first use.
 */
#define _GNU_SOURCE
#include <cpuid.h>
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif

#define XSAVE_HDR_OFFSET 512       /* XSAVE header follows the legacy area */
#define XSAVE_HDR_SIZE 64
#define BIG_BUF_SIZE (256 * 1024)  /* the kernel clamps to its real size */

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static ptrace_fn real_ptrace_fn;
static __thread unsigned char *big_buf; /* one per thread, 64-byte aligned */
static int debug_said;

static ptrace_fn real_ptrace(void)
{
    if (!real_ptrace_fn)
        real_ptrace_fn = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    return real_ptrace_fn;
}

static unsigned char *get_big_buf(void)
{
    if (!big_buf) {
        void *p = NULL;
        if (posix_memalign(&p, 64, BIG_BUF_SIZE) != 0)
            return NULL;
        memset(p, 0, BIG_BUF_SIZE);
        big_buf = p;
    }
    return big_buf;
}

/* Mask of the XSTATE_BV bits whose components lie wholly within the first
 * `len` bytes of a standard-format XSAVE image.  x87 (bit 0) and SSE (bit 1)
 * live in the legacy area; others are located with CPUID leaf 0xD. */
static uint64_t components_within_uncached(size_t len)
{
    uint64_t mask = 0;
    unsigned int a, b, c, d;
    if (len >= XSAVE_HDR_OFFSET + XSAVE_HDR_SIZE)
        mask |= 0x3;
    for (unsigned int i = 2; i < 63; i++) {
        if (!__get_cpuid_count(0xd, i, &a, &b, &c, &d))
            break;
        if (a == 0)          /* component not supported */
            continue;
        if (c & 1)           /* supervisor state: never in the user image */
            continue;
        if ((size_t)b + a <= len)
            mask |= (uint64_t)1 << i;
    }
    return mask;
}

/* CPUID is slow under virtualisation: remember the answer for the last len
 * (UML always uses one size).  Racy updates are harmless: same answer. */
static uint64_t components_within(size_t len)
{
    static size_t cached_len = (size_t)-1;
    static uint64_t cached_mask;
    if (__atomic_load_n(&cached_len, __ATOMIC_ACQUIRE) != len) {
        cached_mask = components_within_uncached(len);
        __atomic_store_n(&cached_len, len, __ATOMIC_RELEASE);
    }
    return cached_mask;
}

static void say(const char *what, size_t caller, size_t real)
{
    if (debug_said)
        return;
    const char *dbg = getenv("UML_XSTATE_SHIM_DEBUG");
    if (dbg && *dbg && *dbg != '0') {
        debug_said = 1;
        fprintf(stderr, "uml_xstate_shim: %s caller=%zu host=%zu\n", what,
                caller, real);
    }
}

static long xstate_get(pid_t pid, struct iovec *uiov)
{
    unsigned char *buf = get_big_buf();
    if (!buf)
        return real_ptrace()(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, uiov);
    struct iovec big = {buf, BIG_BUF_SIZE};
    long r = real_ptrace()(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &big);
    if (r < 0)
        return r;
    size_t n = uiov->iov_len < big.iov_len ? uiov->iov_len : big.iov_len;
    memcpy(uiov->iov_base, buf, n);
    uiov->iov_len = n;
    say("get", n, big.iov_len);
    return r;
}

static long xstate_set(pid_t pid, struct iovec *uiov)
{
    unsigned char *buf = get_big_buf();
    if (!buf)
        return real_ptrace()(PTRACE_SETREGSET, pid, (void *)NT_X86_XSTATE, uiov);
    struct iovec big = {buf, BIG_BUF_SIZE};
    long r = real_ptrace()(PTRACE_GETREGSET, pid, (void *)NT_X86_XSTATE, &big);
    if (r < 0)
        return r;
    size_t real = big.iov_len;
    size_t n = uiov->iov_len;
    if (n >= real) /* caller already gives a whole image: nothing to fix */
        return real_ptrace()(PTRACE_SETREGSET, pid, (void *)NT_X86_XSTATE, uiov);

    uint64_t cur_bv = 0, caller_bv = 0;
    if (real >= XSAVE_HDR_OFFSET + 8)
        memcpy(&cur_bv, buf + XSAVE_HDR_OFFSET, 8);
    memcpy(buf, uiov->iov_base, n);
    if (n >= XSAVE_HDR_OFFSET + 8 && real >= XSAVE_HDR_OFFSET + 8) {
        uint64_t inside = components_within(n);
        memcpy(&caller_bv, buf + XSAVE_HDR_OFFSET, 8);
        uint64_t bv = (caller_bv & inside) | (cur_bv & ~inside);
        memcpy(buf + XSAVE_HDR_OFFSET, &bv, 8);
        /* XCOMP_BV and the reserved header bytes come from the images the
         * kernel handed out (uncompacted: zero), so they stay valid. */
    }
    big.iov_base = buf;
    big.iov_len = real;
    say("set", n, real);
    return real_ptrace()(PTRACE_SETREGSET, pid, (void *)NT_X86_XSTATE, &big);
}

long ptrace(enum __ptrace_request request, ...)
{
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);

    ptrace_fn fn = real_ptrace();
    if (!fn) {
        errno = ENOSYS;
        return -1;
    }
    if ((request == PTRACE_GETREGSET || request == PTRACE_SETREGSET) &&
        (unsigned long)addr == NT_X86_XSTATE && data != NULL) {
        struct iovec *uiov = data;
        int saved = errno;
        long r = request == PTRACE_GETREGSET ? xstate_get(pid, uiov)
                                             : xstate_set(pid, uiov);
        if (r >= 0)
            errno = saved;
        return r;
    }
    return fn((int)request, pid, addr, data);
}
