"""The compiled lockstep fast path against the per-cycle path: microseconds per cycle.

Runs 10 s at 1 kHz of thesis4-cdob and thesis7-self-correcting-sine on the direct backend in
lockstep, with the recording written (CSV) and without a recording directory (as a sweep runs
its points), alternating the per-cycle path (Python calls the drive and the cycle every sample)
and the fast path (LoopCore.run_block: blocks of cycles between flushes in compiled code), and
prints the best and median cost per cycle of each and the ratio of the best, measured in the
same run: wall time (run.json's wall_s), and the main thread's CPU time of the same runs
(``time.thread_time`` around the cycles: on a busy shared host, time preempted by other
processes counts in the wall time only). Target: the fast path at least 5x faster per cycle;
the recordings are identical. Where the time goes: bench/fastpath_breakdown.py.

    python bench/fastpath.py [--repeat 5] [--duration 10]
"""
from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _common import scenario_path, table, verdict

from hil.config import load_config
from hil.session import Session

SCENARIOS = ("thesis4-cdob", "thesis7-self-correcting-sine")
TARGET = 5.0


class FastSession(Session):
    """The session as it runs (the fast path), the CPU time of its cycles kept [s]."""

    cycles_cpu_s = 0.0

    def _cycles(self, clock, bar):
        t0 = time.thread_time()
        try:
            return super()._cycles(clock, bar)
        finally:
            self.cycles_cpu_s = time.thread_time() - t0


class PerCycleSession(FastSession):
    """The same session without the fast path."""

    def _block_cycles(self) -> bool:
        return False


def run_once(cls, name: str, overrides: list[str], record: bool) -> tuple[float, float, str]:
    """(wall and CPU time per cycle [us], digest of samples.csv + diagnostics.csv or "")."""
    cfg = load_config(scenario_path(name), overrides)
    with tempfile.TemporaryDirectory() as d:
        s = cls(cfg, out_dir=d if record else None)
        res = s.run()
        if res.outcome != "completed":
            raise SystemExit(f"{name}: run ended {res.outcome}: {res.stop_reason}")
        h = hashlib.sha256()
        if record:
            for f in ("samples.csv", "diagnostics.csv"):
                h.update((Path(d) / f).read_bytes())
    n = res.summary["cycles"]
    return (res.summary["wall_s"] / n * 1e6, s.cycles_cpu_s / n * 1e6,
            h.hexdigest() if record else "")


def parse_args(argv, doc: str) -> tuple[argparse.Namespace, list[str]]:
    """``--repeat`` and ``--duration`` [s] of a fast-path bench, and the overrides of its runs
    (that duration at 1 kHz)."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--duration", type=float, default=10.0)
    args = ap.parse_args(argv)
    return args, [f"duration_s={args.duration}", "sample_time_s=0.001"]


def main(argv=None) -> int:
    args, overrides = parse_args(argv, __doc__)
    rows, ok_all = [], True
    for name in SCENARIOS:
        for record in (True, False):
            slow, fast, slow_cpu, fast_cpu, digests = [], [], [], [], set()
            for _ in range(args.repeat):
                us, cpu, dg = run_once(PerCycleSession, name, overrides, record)
                slow.append(us)
                slow_cpu.append(cpu)
                digests.add(dg)
                us, cpu, dg = run_once(FastSession, name, overrides, record)
                fast.append(us)
                fast_cpu.append(cpu)
                digests.add(dg)
            ratio = min(slow) / min(fast)
            same = len(digests) == 1
            ok = ratio >= TARGET and same
            ok_all &= ok
            rows.append([name, "csv" if record else "none",
                         f"{min(slow):.2f} / {statistics.median(slow):.2f}",
                         f"{min(fast):.2f} / {statistics.median(fast):.2f}", f"{ratio:.1f}x",
                         f"{min(slow_cpu):.2f} / {min(fast_cpu):.2f}",
                         f"{min(slow_cpu) / min(fast_cpu):.1f}x",
                         ("yes" if same else "NO") if record else "-", f">= {TARGET:g}x",
                         verdict(ok)])
    print(table(rows, ["scenario (1 kHz)", "recording", "per-cycle us (best / median)",
                       "fast us (best / median)", "ratio", "CPU us (per-cycle / fast)",
                       "CPU ratio", "identical", "target", ""]))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
