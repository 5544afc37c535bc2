"""``hil hub``: the loopback CAN hub (socketcand protocol) on its own."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("hub", help="run the loopback CAN hub (socketcand protocol)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=29536)
    p.set_defaults(func=run)


def run(args) -> int:
    from virtual_servo.hub import main

    return main(["--host", args.host, "--port", str(args.port)]) or 0
