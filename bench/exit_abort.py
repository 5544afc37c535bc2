"""Aborts at exit after reading a recording: the plain interpreter exit against ``hil``'s.

A process that reads a recording with pyarrow and then exits can abort in Arrow's C++ static
destructors ("terminate called without an active exception", SIGABRT) on a busy host. Each
run here is a fresh Python process that reads one bilateral recording with
:func:`hil.recorder.read_recording` and exits with code 2, either by ``sys.exit`` (``plain``)
or by :func:`hil.cli.main.exit_without_static_destructors` (``console``, what the ``hil``
command does). The two kinds alternate run by run, ``--parallel`` processes at a time, with
``--hogs`` CPU-bound processes beside them, so both see the same load.

Printed per kind: runs, exit 2, aborted (SIGABRT), other. Target: ``console`` aborts never,
where ``plain`` aborts at least once in the same run (else the load did not show the race,
and the run says so).

    python bench/exit_abort.py [--runs 300] [--parallel 3] [--hogs 2]
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from _common import ROOT, load_line, table, verdict

READ = ("import sys\n"
        "from hil.recorder import read_recording\n"
        "import hil.bilateral as bl\n"
        "read_recording(sys.argv[1], known=bl.COLUMNS)\n")
EXITS = {"plain": "sys.exit(2)\n",
         "console": ("from hil.cli.main import exit_without_static_destructors\n"
                     "exit_without_static_destructors(2)\n")}


def make_recording(where: Path) -> Path:
    """A bilateral recording of a bundled scenario (8 s, CSV, as the split-run tests make):
    the kind of file ``hil join``, ``plot`` and ``report`` read."""
    out = where / "rec"
    hil = Path(sys.executable).with_name("hil")
    subprocess.run([str(hil), "run", "bilateral5b-self-correcting-sine", "--out", str(out),
                    "--quiet", "--no-plots"], check=True, timeout=600,
                   stdout=subprocess.DEVNULL)
    return out


def one(kind: str, rec: Path) -> int:
    return subprocess.run([sys.executable, "-c", READ + EXITS[kind], str(rec)],
                          capture_output=True, timeout=300, cwd=ROOT).returncode


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300, help="processes per kind")
    ap.add_argument("--parallel", type=int, default=3, help="processes at a time")
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside them")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rec = make_recording(Path(tmp))
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(a.hogs)]
        print(load_line("before"))
        try:
            kinds = [k for _ in range(a.runs) for k in EXITS]
            with ThreadPoolExecutor(a.parallel) as pool:
                codes = list(pool.map(lambda k: one(k, rec), kinds))
        finally:
            for h in hogs:
                h.kill()
        print(load_line("after"))
    rows, aborted = [], {}
    for kind in EXITS:
        got = [c for k, c in zip(kinds, codes) if k == kind]
        aborted[kind] = sum(c == -signal.SIGABRT for c in got)
        rows.append([kind, len(got), sum(c == 2 for c in got), aborted[kind],
                     sum(c not in (2, -signal.SIGABRT) for c in got)])
    print(table(rows, ["exit", "runs", "exit 2", "aborted", "other"]))
    shown = aborted["plain"] > 0
    ok = aborted["console"] == 0 and all(r[4] == 0 for r in rows)
    print(f"console never aborts: {verdict(ok)}"
          + ("" if shown else " (but plain never aborted either: the race did not show)"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
