"""Bilateral control split over loopback UDP against the same scenario in one process.

For each scenario: the robot node (``hil robot SCENARIO``: the slave drive and the slave's half
of the law) and the master node (``hil run SCENARIO --set link.transport=udp``) as two
processes, both in real time, the scenario's delay emulated on top at each receiver; then the
same scenario in one process, in real time and in lockstep. Printed: each run's outcome (the
target: the split ends as the one-process run does), the metrics the bilateral runs report
(run.json ``metrics``; position and force tracking on recorded truth where one process has it,
on the slave as received at the master over the split: see docs/link-protocol.md §11, so the
split's position error (x_m against x_s at one time) and its force-control error (the contact
force against the reference) carry the backward delay; position and force *tracking* take
the best shift and do not), and the split's ratios against one process in real time. No
metric here is tuned: the scenarios run as committed.

    python bench/link_bilateral.py [--repeats 1] [--scenarios bilateral5b-self-correcting-sine ...]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from link_udp import one_process, split

from _common import load_line, table, verdict

SCENARIOS = ("bilateral5b-self-correcting-sine", "bilateral9b-wave-sine",
             "bilateral9d-tdpa-position-force", "bilateral8-force-self-correcting")
METRICS = (("position_error_rms_m", 1e3, "mm"), ("position_tracking_rms_m", 1e3, "mm"),
           ("force_tracking_rel_rms", 1.0, ""),
           ("max_penetration_m", 1e3, "mm"), ("rtt_est_rmse_s", 1e3, "ms"),
           ("contact_force_error_rel", 1.0, ""))


def fmt(run: dict, key: str, scale: float, unit: str) -> str:
    v = run["metrics"].get(key)
    return "-" if v is None else f"{v * scale:.3g}{(' ' + unit) if unit else ''}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    args = ap.parse_args(argv)
    print(load_line("before"))
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for scenario in args.scenarios:
            for r in range(args.repeats):
                name = f"{scenario}-{r}"
                run, rj = split(tmp, name, scenario, [], [],
                                robot_args=("--watchdog-cycles", "200"))
                rt = one_process(tmp, scenario, True, [])
                ls = one_process(tmp, scenario, False, [])
                same = run["outcome"] == rt["outcome"] == ls["outcome"]
                rows.append([f"{scenario} #{r + 1}: outcome split / one rt / one lockstep",
                             f"{run['outcome']} / {rt['outcome']} / {ls['outcome']}",
                             "the same", verdict(same)])
                if run["stop_reason"]:
                    rows.append(["  split stop reason", run["stop_reason"][:70], "", ""])
                for key, scale, unit in METRICS:
                    if run["metrics"].get(key) is None and rt["metrics"].get(key) is None:
                        continue
                    a, b = run["metrics"].get(key), rt["metrics"].get(key)
                    ratio = f"{a / b:.2f}x" if a is not None and b else "-"
                    rows.append([f"  {key} split / one rt / one lockstep",
                                 f"{fmt(run, key, scale, unit)} / {fmt(rt, key, scale, unit)} / "
                                 f"{fmt(ls, key, scale, unit)} ({ratio})", "reported", ""])
                link = run.get("link", {})
                if link.get("link_rtt_median_s") is not None:
                    rows.append(["  link round trip median / p99 (echo)",
                                 f"{link['link_rtt_median_s'] * 1e3:.3f} / "
                                 f"{link['link_rtt_p99_s'] * 1e3:.3f} ms", "", ""])
                rows.append(["  missed deadlines master / robot",
                             f"{run['timing']['missed_cycles']} / "
                             f"{rj.get('timing', {}).get('missed_cycles')}", "counted", ""])
    print(table(rows, ["measure", "measured", "target", ""]))
    print(load_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
