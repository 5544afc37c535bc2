"""Bilateral sessions over CANopen: master and slave as CiA 402 nodes 5 and 6 on one bus
(docs/bilateral.md "Backends"), against the direct backend in the same run.

- speed: a bilateral lockstep run (1 kHz) over CANopen with both nodes in-process (``hilsync``)
  at least 5x real time; the direct backend's speed beside it; the median of ``REPEATS`` runs
  (wall clock, so a busy host reads slower: CPU time of this process is shown too);
- agreement: the CANopen run's metrics against the direct run's (lockstep: the same seeds,
  the per-mille force and encoder quantisation the only difference);
- for information, the same over the loopback hub (one servo process serving both nodes).

    python bench/bilateral_can.py [--no-hub]
"""
from __future__ import annotations

import statistics
import sys
import time

from _common import scenario_path, table, verdict

from hil.bilateral import load_bilateral
from hil.bilateral_session import run_bilateral

SCENARIOS = ("bilateral1-no-delay", "bilateral5b-self-correcting-sine")
INPROC = ("drives.master=../drives/virtual-servo-inprocess-master.yaml",
          "drives.slave=../drives/virtual-servo-inprocess-slave.yaml")
HUB = ("configs/drives/virtual-servo-hub-master.yaml",
       "configs/drives/virtual-servo-hub-slave.yaml")
REPEATS = 3
TARGET_X = 5.0
METRICS = ("position_error_rms_m", "force_error_rms_N", "force_tracking_rms_N",
           "peak_contact_force_N")


def timed(loaded) -> tuple[float, float, dict, str]:
    """(wall speed x real time, CPU speed x real time, metrics, outcome) of one run."""
    c0 = time.process_time()
    res = run_bilateral(loaded)
    cpu = time.process_time() - c0
    m = res.summary["metrics"]
    return m["speed_x_realtime"], m["simulated_s"] / cpu, m, res.outcome


def median_run(loaded) -> tuple[float, float, dict, str]:
    runs = [timed(loaded) for _ in range(REPEATS)]
    return (statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs),
            runs[-1][2], runs[-1][3])


def hub_run(name: str) -> tuple[float, dict, str] | None:
    import dataclasses

    from virtual_servo.testing import ROOT, servo_process

    with servo_process(HUB[0], str(ROOT / HUB[1]), hub=True, timeout=60.0) as servo:
        loaded = load_bilateral(scenario_path(name), [f"drives.master=../../{HUB[0]}",
                                                      f"drives.slave=../../{HUB[1]}"])

        def fix(axis):
            bus = dataclasses.replace(axis.drive.bus, options=dict(axis.drive.bus.options,
                                                                   port=servo.hub_port))
            return dataclasses.replace(axis, drive=dataclasses.replace(axis.drive, bus=bus))

        loaded = dataclasses.replace(loaded, master=fix(loaded.master), slave=fix(loaded.slave))
        res = run_bilateral(loaded)
    return res.summary["metrics"]["speed_x_realtime"], res.summary["metrics"], res.outcome


def fmt(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def main() -> int:
    hub = "--no-hub" not in sys.argv[1:]
    ok_all = True
    rows, diffs = [], []
    for name in SCENARIOS:
        xd, cd, md, od = median_run(load_bilateral(scenario_path(name)))
        xc, cc, mc, oc = median_run(load_bilateral(scenario_path(name), list(INPROC)))
        ok = oc == od == "completed" and xc >= TARGET_X
        ok_all &= ok
        rows.append([name, "direct", od, f"{xd:.1f}", f"{cd:.1f}", ""])
        rows.append([name, "canopen in-process", oc, f"{xc:.2f}", f"{cc:.2f}",
                     f"{verdict(ok)} (>= {TARGET_X:g}x)"])
        if hub:
            xh, mh, oh = hub_run(name)
            rows.append([name, "canopen hub process", oh, f"{xh:.2f}", "-", "(information)"])
        for k in METRICS:
            a, b = md.get(k), mc.get(k)
            d = None if a is None or b is None else b - a
            diffs.append([name, k, fmt(a), fmt(b), fmt(d)])
    print(f"bilateral lockstep at 1 kHz, speed x real time (median of {REPEATS}; CPU: "
          "simulated time / this process's CPU time)")
    print(table(rows, ["scenario", "backend", "outcome", "wall x", "CPU x", "target"]))
    print()
    print("CANopen (in-process, nodes 5 and 6 on one bus) against direct")
    print(table(diffs, ["scenario", "metric", "direct", "canopen", "difference"]))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
