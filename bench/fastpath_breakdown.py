"""Where a cycle of the lockstep fast path goes: microseconds per cycle, per stage, one run.

For thesis4-cdob and thesis7-self-correcting-sine (1 kHz, lockstep, direct backend), with the
CSV recording written and without a recording directory (as a sweep runs its points), it runs
the per-cycle path and the fast path alternately (``--repeat`` times each). Times are the
main thread's CPU time (``time.thread_time``: a busy shared host preempting the run adds
nothing), each row the best over the repeats (noise only adds). The fast path's cycles
(``Session._cycles``) are split, timed at block granularity (wrappers around the per-block
calls, about 1 us a call next to blocks of hundreds of cycles), into:

- compiled block: ``LoopCore.run_block`` (the plant, the loop stages, the estimator) less the
  input refill it calls back into Python for;
- input refill: ``CycleInputs`` (numpy: reference and link delays, 4096 cycles a call);
- metrics: ``RunStats.add`` (numpy, the online run.json metrics);
- CSV format: ``format_into`` (both files); file write: the rest of the recorder's append
  (without a recording: what the recorder does besides the metrics);
- session: the rest (the block loop in Python, progress, signals).

The compiled block is split further by replaying that run's own data, in the same process,
through the plant alone (``Plant.step_many`` over the forces the run latched: it must end
where the run's plant ended) and through a fresh delay estimator alone (``update_many`` over
the run's u_f, y_f, a cycle behind, as the gate feeds it): what remains are the loop stages
(link, robot DOB/RFOB, master PD/CDOB/Smith, shaper, gates, safety, the record row).

The shared work (everything but the session's and the per-cycle path's Python) bounds what
any fast path can gain: ratio <= per-cycle / shared; with E the estimator's cost alone,
ratio <= per-cycle / E.

    python bench/fastpath_breakdown.py [--repeat 5] [--duration 10]
"""
from __future__ import annotations

import sys
import tempfile
import time
from contextlib import contextmanager

import numpy as np
from fastpath import FastSession, PerCycleSession, parse_args, run_once

from _common import scenario_path, table

import hil.recorder as recorder_mod
from hil import metrics
from hil._cycle import ALL_COLUMNS
from hil.config import load_config
from hil.session import Session
from virtual_servo.direct import DirectDrive
from virtual_servo.plant import plant_from_config

SCENARIOS = ("thesis4-cdob", "thesis7-self-correcting-sine")
_C = {name: i for i, name in enumerate(ALL_COLUMNS)}


class _Timer:
    """Seconds spent in wrapped calls, by name."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}

    def wrap(self, name, fn):
        def timed(*args, **kwargs):
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.s[name] = self.s.get(name, 0.0) + time.thread_time() - t0
        return timed


@contextmanager
def _patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def fast_run(name: str, overrides: list[str], record: bool):
    """One timed fast-path run: (session, CPU seconds by part and in all, cycles)."""
    tm = _Timer()
    cfg = load_config(scenario_path(name), overrides)
    with tempfile.TemporaryDirectory() as d, \
            _patched(recorder_mod, "format_into", tm.wrap("csv", recorder_mod.format_into)), \
            _patched(recorder_mod.Recorder, "append",
                     tm.wrap("append", recorder_mod.Recorder.append)), \
            _patched(metrics.RunStats, "add", tm.wrap("metrics", metrics.RunStats.add)), \
            _patched(DirectDrive, "run_block", tm.wrap("block", DirectDrive.run_block)):
        s = FastSession(cfg, out_dir=d if record else None)
        s.core.source = tm.wrap("refill", s.core.source)
        res = s.run()
    if res.outcome != "completed":
        raise SystemExit(f"{name}: run ended {res.outcome}: {res.stop_reason}")
    tm.s["all"] = s.cycles_cpu_s
    return s, tm.s, res.summary["cycles"]


def per_cycle_run(name: str, overrides: list[str], record: bool) -> float:
    """CPU seconds per cycle of one per-cycle-path run."""
    return run_once(PerCycleSession, name, overrides, record)[1] * 1e-6


def replay_plant(s: Session, n: int, repeat: int) -> float:
    """Seconds per cycle of the plant alone over the forces run ``s`` latched."""
    f = s.rec[:n - 1, _C["f_applied"]]
    lim = s.cfg.safety.force_limit_N
    forces = np.ascontiguousarray(np.clip(np.where(np.isfinite(f), f, 0.0), -lim, lim))
    best = np.inf
    for _ in range(repeat):
        p = plant_from_config(s.cfg.plant, s.cfg.sample_time_s, s.cfg.seed)
        t0 = time.thread_time()
        p.step_many(forces)
        best = min(best, time.thread_time() - t0)
    if p.x != s.drive.plant.x:
        raise SystemExit("the plant replay did not end where the run's plant ended")
    return best / n


def replay_estimator(name: str, s: Session, overrides: list[str], n: int,
                     repeat: int) -> float:
    """Seconds per cycle of the estimator alone over run ``s``'s u_f, y_f (0.0 if none)."""
    if s.estimator is None:
        return 0.0
    cfg = load_config(scenario_path(name), overrides)
    best = np.inf
    for _ in range(repeat):
        fresh = Session(cfg)
        u = np.concatenate(([fresh.master.u_f], s.rec[:n - 1, _C["u_f"]]))
        y = np.concatenate(([fresh.master.y_f], s.rec[:n - 1, _C["y_f"]]))
        t0 = time.thread_time()
        fresh.estimator.update_many(u, y)
        best = min(best, time.thread_time() - t0)
    if (fresh.estimator.lag, fresh.estimator.r_max) != (s.estimator.lag, s.estimator.r_max) \
            and not np.isnan(fresh.estimator.lag):
        print(f"note: {name}: the estimator replay ended elsewhere than the run's estimator")
    return best / n


def main(argv=None) -> int:
    args, overrides = parse_args(argv, __doc__)
    if args.duration * 1000 > 32768:
        raise SystemExit("--duration: at most 32.7 s (the replays read the whole run from the "
                         "record ring)")
    us = 1e6
    for name, record in ((n, r) for n in SCENARIOS for r in (True, False)):
        slow, parts, last = [], {}, None
        for _ in range(args.repeat):
            slow.append(per_cycle_run(name, overrides, record))
            last = fast_run(name, overrides, record)
            for key, v in last[1].items():
                parts[key] = min(parts.get(key, np.inf), v)
        assert last is not None
        s, _, n = last
        fast = parts["all"] / n
        # the replays are short: many of them (the best is the least disturbed)
        plant = replay_plant(s, n, 4 * args.repeat)
        est = replay_estimator(name, s, overrides, n, 4 * args.repeat)
        refill = parts.get("refill", 0.0) / n
        block = parts["block"] / n - refill
        rows = [
            ("plant (replayed alone)", plant),
            ("delay estimator (replayed alone)", est),
            ("loop stages (compiled block less the two)", block - plant - est),
            ("input refill (numpy)", refill),
            ("metrics (numpy)", parts["metrics"] / n),
        ]
        if record:
            rows += [("CSV format", parts["csv"] / n),
                     ("file write", (parts["append"] - parts["metrics"] - parts["csv"]) / n)]
        else:
            rows += [("recorder (the kept columns, in memory)",
                      (parts["append"] - parts["metrics"]) / n)]
        session = fast - sum(v for _, v in rows)
        rows.append(("session (the rest: Python between blocks)", session))
        shared = fast - session
        p = min(slow)
        what = "CSV recording" if record else "no recording"
        print(f"{name} (1 kHz, {n} cycles, {what}; CPU time, best of {args.repeat})")
        print(table([[label, f"{v * us:.3f}", f"{100 * v / fast:.0f} %"] for label, v in rows]
                    + [["fast path", f"{fast * us:.3f}", "100 %"],
                       ["per-cycle path", f"{p * us:.3f}", ""]],
                    ["stage", "us/cycle", "share"]))
        print(f"ratio {p / fast:.2f}x; bounds: per-cycle / shared work {p / shared:.2f}x"
              + (f", per-cycle / estimator alone {p / est:.2f}x" if est else "") + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
