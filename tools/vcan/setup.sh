#!/usr/bin/env bash
# Set up what tools/vcan/run_in_vcan.py needs for its user-mode-linux guest:
#   Debian packages user-mode-linux, iproute2, kmod, gcc, libc6-dev (apt-get, only
#   when something is missing), and the xstate LD_PRELOAD shim built into the cache
#   dir ($SMITH_HIL_VCAN_CACHE, default <repo>/.cache/vcan).
# Idempotent and bounded: a warm run only checks and returns.
# Exit codes: 0 ready; 90 cannot be set up here (reason on stderr: not Debian/x86_64,
# not root, apt-get unavailable or failing); anything else is a bug.
set -u -o pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
CACHE="${SMITH_HIL_VCAN_CACHE:-$REPO/.cache/vcan}"
APT_TIMEOUT="${SMITH_HIL_VCAN_APT_TIMEOUT:-300}"   # seconds, for each apt-get call
PKGS=(user-mode-linux iproute2 kmod gcc libc6-dev)

say() { echo "setup.sh: $*" >&2; }
cannot() { say "cannot set up the vcan guest: $*"; exit 90; }

[ "$(uname -s)" = Linux ] && [ "$(uname -m)" = x86_64 ] \
    || cannot "needs an x86_64 Linux host (this is $(uname -s) $(uname -m))"
mkdir -p "$CACHE" || cannot "cannot create $CACHE"

# One set-up at a time (several test runs may start together).
exec 9>"$CACHE/setup.lock"
if command -v flock >/dev/null; then
    flock -w "$((APT_TIMEOUT * 2 + 60))" 9 || cannot "timed out waiting for $CACHE/setup.lock"
fi

have_all() {
    { [ -x /usr/bin/linux.uml ] || [ -x /usr/bin/linux ]; } \
        && ls /usr/lib/uml/modules/*/kernel/drivers/net/can/vcan.ko >/dev/null 2>&1 \
        && command -v ip >/dev/null && command -v insmod >/dev/null \
        && command -v gcc >/dev/null && [ -e /usr/include/stdio.h ]
}

t0=$(date +%s%N)
if have_all; then
    installed="packages already present"
else
    command -v apt-get >/dev/null || cannot "apt-get is not available (install: ${PKGS[*]})"
    SUDO=()
    if [ "$(id -u)" != 0 ]; then
        if command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
            SUDO=(sudo -n)
        else
            cannot "not root and no password-less sudo (install: ${PKGS[*]})"
        fi
    fi
    export DEBIAN_FRONTEND=noninteractive
    apt_opts=(-q -o DPkg::Lock::Timeout=120 -o Acquire::Retries=2)
    log="$CACHE/apt.log"
    say "installing ${PKGS[*]} (log: $log)"
    if ! timeout "$APT_TIMEOUT" "${SUDO[@]}" apt-get "${apt_opts[@]}" update >"$log" 2>&1; then
        cannot "apt-get update failed or timed out: $(tail -n 1 "$log")"
    fi
    if ! timeout "$APT_TIMEOUT" "${SUDO[@]}" apt-get "${apt_opts[@]}" install -y \
            --no-install-recommends "${PKGS[@]}" >>"$log" 2>&1; then
        cannot "apt-get install failed or timed out: $(tail -n 1 "$log")"
    fi
    have_all || cannot "packages installed but user-mode-linux kernel or its vcan module is missing"
    ms=$(( ($(date +%s%N) - t0) / 1000000 ))
    installed="packages installed in $((ms / 1000)).$(printf '%03d' $((ms % 1000))) s"
fi

# The xstate shim (see uml_xstate_shim.c): rebuilt when the source is newer.
SRC="$HERE/uml_xstate_shim.c"
SO="$CACHE/uml_xstate_shim.so"
if [ ! -e "$SO" ] || [ "$SRC" -nt "$SO" ]; then
    tmp="$SO.tmp.$$"
    if ! timeout 120 gcc -O2 -Wall -shared -fPIC -o "$tmp" "$SRC" -ldl 2>"$CACHE/shim-build.log"; then
        rm -f "$tmp"
        cannot "building the xstate shim failed: $(tail -n 3 "$CACHE/shim-build.log")"
    fi
    mv -f "$tmp" "$SO"
    shim="shim built"
else
    shim="shim up to date"
fi
say "ready ($installed; $shim: $SO)"
