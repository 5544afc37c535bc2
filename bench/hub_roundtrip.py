"""Round-trip latency and one-way throughput through virtual_servo.hub.

    .venv/bin/python bench/hub_roundtrip.py [-n 2000] [--host H --port P]

Without --port it starts an in-process hub on 127.0.0.1 (port 0).  Two
python-can socketcand clients ping-pong one frame; the round trip is
client A -> hub -> client B -> hub -> client A (4 TCP hops, 2 hub passes).
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import can  # noqa: E402

from virtual_servo.hub import CanHub  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-n", type=int, default=2000, help="ping-pongs")
    p.add_argument("--burst", type=int, default=20000, help="frames for the one-way test")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=None, help="use a running hub")
    p.add_argument("--tcp-tune", action="store_true", help="python-can tcp_tune=True")
    args = p.parse_args(argv)
    # python-can's client warns each time a 1024-byte read splits a frame
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)

    hub = None
    if args.port is None:
        hub = CanHub(args.host, 0).start()
        host, port = hub.address
    else:
        host, port = args.host, args.port
    kw = dict(interface="socketcand", host=host, port=port, channel="can0", tcp_tune=args.tcp_tune)
    a, b = can.Bus(**kw), can.Bus(**kw)
    try:
        b.send(can.Message(arbitration_id=0x7F0, is_extended_id=False))  # both live
        a.recv(2.0)
        rtts = []
        for i in range(args.n):
            m = can.Message(arbitration_id=0x10, data=i.to_bytes(4, "little"), is_extended_id=False)
            t = time.perf_counter()
            a.send(m)
            got = b.recv(2.0)
            b.send(can.Message(arbitration_id=0x11, data=got.data, is_extended_id=False))
            back = a.recv(2.0)
            rtts.append(time.perf_counter() - t)
            assert back is not None and bytes(back.data) == bytes(m.data)
        rtts.sort()
        q = lambda f: rtts[min(len(rtts) - 1, int(f * len(rtts)))] * 1e6  # noqa: E731
        print(f"ping-pong x{args.n}: median {statistics.median(rtts) * 1e6:.0f} us  "
              f"p90 {q(0.90):.0f} us  p99 {q(0.99):.0f} us  max {rtts[-1] * 1e6:.0f} us")

        t = time.perf_counter()
        for i in range(args.burst):
            a.send(can.Message(arbitration_id=0x20, data=i.to_bytes(4, "little"), is_extended_id=False))
            if i % 500 == 499:                 # keep within the hub's per-client queue
                for _ in range(500):
                    assert b.recv(2.0) is not None
        for _ in range(args.burst % 500):
            assert b.recv(2.0) is not None
        dt = time.perf_counter() - t
        print(f"one-way x{args.burst}: {args.burst / dt:,.0f} frames/s")
        if hub is not None:
            print("hub stats:", hub.stats)
    finally:
        a.shutdown()
        b.shutdown()
        if hub is not None:
            hub.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
