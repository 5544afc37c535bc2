"""The zenoh transport's overhead against raw UDP, measured in one run.

The split loop of ``bench/link_udp.py`` part 1 (thesis2, the CDOB, no emulated delay on top,
both nodes in real time at 1 kHz over loopback), run over UDP and over zenoh (peer mode, TCP
on loopback) alternately, ``--repeats`` times each, so both see the same machine. Per
transport, the medians over its runs of: the share of master cycles with fresh feedback, the
link's own round trip (echo: the master's receive stamp less its send time less what the robot
held the command), its p99, the master's lateness p99 and missed deadlines; then the
zenoh / UDP ratio of each. The figures are timings and counts (no estimate is involved).

    python bench/link_zenoh.py [--seconds 10] [--repeats 3] [--priority 80]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from statistics import median

from link_udp import fresh_share, split

from _common import load_line, table

LISTEN = {"udp": "udp://127.0.0.1:0", "zenoh": "zenoh+tcp://127.0.0.1:0/bench"}


def one(tmp: Path, transport: str, i: int, seconds: float, priority: int) -> dict:
    name = f"{transport}-{i}"
    rt_m = [f"realtime.priority={priority}", "realtime.cpu=1"] if priority else []
    rt_r = [f"realtime.priority={priority}", "realtime.cpu=0"] if priority else []
    run, rj = split(tmp, name, "thesis2-smith-right-delay",
                    [f"duration_s={seconds}", "link.round_trip.delay_s=0",
                     "controller.kind=cdob", *rt_m], rt_r, listen=LISTEN[transport])
    share, cycles = fresh_share(tmp / f"{name}-master")
    link, timing = run["link"], run["timing"]
    return {"outcome": run["outcome"], "fresh": share,
            "rtt_median": link["link_rtt_median_s"], "rtt_p99": link["link_rtt_p99_s"],
            "lateness_p99": timing["lateness_p99_s"], "missed": timing["missed_cycles"],
            "robot_missed": rj["timing"]["missed_cycles"], "cycles": cycles}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each run [s]")
    ap.add_argument("--repeats", type=int, default=3, help="runs per transport")
    root = os.geteuid() == 0
    ap.add_argument("--priority", type=int, default=80 if root else 0,
                    help="SCHED_FIFO priority of both nodes (default 80 as root, else 0); the "
                         "robot node pinned to CPU 0, the master to CPU 1 (as link_udp.py)")
    args = ap.parse_args(argv)
    print(load_line("before"))
    runs: dict[str, list[dict]] = {"udp": [], "zenoh": []}
    with tempfile.TemporaryDirectory() as td:
        for i in range(args.repeats):
            for transport in runs:
                r = one(Path(td), transport, i, args.seconds, args.priority)
                runs[transport].append(r)
                print(f"  {transport} run {i + 1}: {r['outcome']}, fresh {r['fresh'] * 100:.2f} %, "
                      f"round trip median {r['rtt_median'] * 1e6:.0f} us, p99 "
                      f"{r['rtt_p99'] * 1e6:.0f} us, missed {r['missed']} (robot "
                      f"{r['robot_missed']})", flush=True)
    med = {t: {k: median(r[k] for r in rs) for k in ("fresh", "rtt_median", "rtt_p99",
                                                      "lateness_p99", "missed")}
           for t, rs in runs.items()}
    u, z = med["udp"], med["zenoh"]
    rows = [
        ["fresh feedback, master cycles", f"{u['fresh'] * 100:.2f} %", f"{z['fresh'] * 100:.2f} %",
         f"{z['fresh'] / u['fresh']:.3f}" if u["fresh"] else "-"],
        ["link round trip median (echo)", f"{u['rtt_median'] * 1e6:.0f} us",
         f"{z['rtt_median'] * 1e6:.0f} us", f"{z['rtt_median'] / u['rtt_median']:.2f}"],
        ["link round trip p99", f"{u['rtt_p99'] * 1e6:.0f} us", f"{z['rtt_p99'] * 1e6:.0f} us",
         f"{z['rtt_p99'] / u['rtt_p99']:.2f}"],
        ["master lateness p99", f"{u['lateness_p99'] * 1e6:.0f} us",
         f"{z['lateness_p99'] * 1e6:.0f} us",
         f"{z['lateness_p99'] / u['lateness_p99']:.2f}" if u["lateness_p99"] else "-"],
        ["master missed deadlines", f"{u['missed']:g}", f"{z['missed']:g}", ""],
    ]
    print(f"medians of {args.repeats} runs of {args.seconds:g} s each, alternating:")
    print(table(rows, ["measure", "udp", "zenoh", "zenoh / udp"]))
    print(load_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
