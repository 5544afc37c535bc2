"""``hil servo DRIVE.yaml``: run the virtual servo as its own process on the configured bus."""
from __future__ import annotations

from hil.cli.common import BadInput, add_config_args, load


def register(sub) -> None:
    p = sub.add_parser("servo", help="run the virtual servo (CANopen node or serial endpoint)")
    add_config_args(p, "DRIVE.yaml")
    p.add_argument("--hub", action="store_true",
                   help="also start the loopback CAN hub (socketcand protocol) in this process")
    p.add_argument("--hub-port", type=int, default=None, help="hub port (default: bus options port)")
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = load(args)
    kind = cfg.drive.kind
    rt = cfg.realtime
    if rt.priority or rt.cpu >= 0 or rt.lock_memory:
        from hil.rtsched import apply_realtime_settings

        for warning in apply_realtime_settings(rt.priority, rt.cpu, rt.lock_memory):
            print(f"warning: {warning}", flush=True)
    if kind == "canopen":
        from virtual_servo.canopen_node import run_servo

        hub = None
        if args.hub:
            from virtual_servo.hub import CanHub

            port = args.hub_port if args.hub_port is not None else int(
                cfg.drive.bus.options.get("port", 29536))
            hub = CanHub(host=cfg.drive.bus.options.get("host", "127.0.0.1"), port=port).start()
            host, hport = hub.address
            print(f"hub listening on {host}:{hport}", flush=True)
            if cfg.drive.bus.interface == "socketcand":
                import dataclasses

                bus = dataclasses.replace(cfg.drive.bus, options=dict(
                    cfg.drive.bus.options, host=host, port=hport))
                cfg = dataclasses.replace(cfg, drive=dataclasses.replace(cfg.drive, bus=bus))
        try:
            run_servo(cfg)
        finally:
            if hub is not None:
                hub.stop()
        return 0
    if kind == "serial":
        from virtual_servo.serial_endpoint import run_serial_servo

        run_serial_servo(cfg)
        return 0
    raise BadInput(f"drive.kind {kind!r}: the virtual servo runs as a canopen node or serial endpoint")
