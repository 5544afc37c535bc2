"""Bilateral control split over loopback UDP against the same scenario in one process.

For each scenario: the robot node (``hil robot SCENARIO``: the slave drive and the slave's half
of the law) and the master node (``hil run SCENARIO --set link.transport=udp``) as two
processes, both in real time, the scenario's delay emulated on top at each receiver; then the
same scenario in one process, in real time and in lockstep. Printed: each run's outcome (the
target: the split ends as the one-process run does), and the metrics the bilateral runs report
(run.json ``metrics``) three ways: the split on truth (``hil join``: the slave's own values
from the robot node's robot.csv, paired with the master's cycles on the wall clock), the
split as received (the master's own run.json: the slave as received at the master, so its
position error and force-control error carry the backward delay; see docs/link-protocol.md
§11), and one process in real time and in lockstep (on truth); the ratio is the split on
truth against one process in real time. No metric here is tuned: the scenarios run as
committed.

    python bench/link_bilateral.py [--repeats 1] [--scenarios bilateral5b-self-correcting-sine ...]
"""
from __future__ import annotations

import argparse
import json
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


def joined(master: Path, robot: Path) -> dict | None:
    """The split's run.json joined with the robot's recording (``hil join``), or None where
    the two cannot be joined (a run that stopped before its session)."""
    from hil.node.join import JoinError, join

    try:
        out, _, _ = join(master, robot, force=True)
    except (JoinError, OSError, ValueError):
        return None
    return json.loads((out / "run.json").read_text())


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
                truth = joined(tmp / f"{name}-master", tmp / f"{name}-robot")
                if truth is None:
                    rows.append(["  split on truth", "not joined (no session)", "", ""])
                    truth = {"metrics": {}, "joined": {}}
                else:
                    jj = truth["joined"]
                    rows.append(["  joined: master cycles paired / unpaired robot cycles",
                                 f"{jj['matched_cycles']} of {jj['master_cycles']} / "
                                 f"{jj['robot_cycles_unpaired']}", "counted", ""])
                for key, scale, unit in METRICS:
                    if run["metrics"].get(key) is None and rt["metrics"].get(key) is None:
                        continue
                    a, b = truth["metrics"].get(key), rt["metrics"].get(key)
                    ratio = f"{a / b:.2f}x" if a is not None and b else "-"
                    rows.append([f"  {key} split truth / as received / one rt / one lockstep",
                                 f"{fmt(truth, key, scale, unit)} / {fmt(run, key, scale, unit)}"
                                 f" / {fmt(rt, key, scale, unit)} / {fmt(ls, key, scale, unit)}"
                                 f" ({ratio})", "reported", ""])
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
