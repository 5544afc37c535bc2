"""``hil servo DRIVE.yaml [DRIVE2.yaml ...]``: run the virtual servo as its own process on the
configured bus; several CANopen drive files with equal ``drive.bus`` sections run one node each on
that bus, from this one process (a bilateral set-up's master and slave: ``hil servo
configs/drives/virtual-servo-hub-master.yaml configs/drives/virtual-servo-hub-slave.yaml --hub``).

Exit codes: 0 stopped by SIGINT/SIGTERM, 2 bad input (config, hub port in use, a serial port
spec the servo refuses, such as a non-loopback host), 3 the bus went away (the hub it was on
stopped), 1 a bus that cannot be opened or an internal error.
"""
from __future__ import annotations

from hil.cli.common import EXIT_INTERNAL, BadInput, eprint, load


def register(sub) -> None:
    p = sub.add_parser(
        "servo", help="run the virtual servo (CANopen node or serial endpoint)",
        description="Run the virtual servo on the bus or port of a drive file (drive.kind "
                    "canopen: a CiA 402 node on drive.bus; serial: an endpoint on drive.port) "
                    "until SIGINT/SIGTERM. Exit 0 when stopped, 2 bad input, 3 bus lost.")
    p.add_argument("config", metavar="DRIVE.yaml", nargs="+",
                   help="drive file (configs/drives/*.yaml) naming the bus or port and the "
                        "plant the servo emulates; several canopen files with equal drive.bus "
                        "sections and distinct drive.node_id: one node each on that bus")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key of the drive file (of every one given), e.g. --set "
                        "drive.node_id=6 (repeatable)")
    p.add_argument("--hub", action="store_true",
                   help="also run the loopback CAN hub (socketcand protocol) in this process; "
                        "the servo is attached to it directly")
    p.add_argument("--hub-port", type=int, default=None,
                   help="hub port (default: drive.bus.options.port; 0 = a free port, printed)")
    p.set_defaults(func=run)


def _load_all(args) -> list:
    """The RunConfig of every drive file; several must be canopen nodes of one bus."""
    import argparse

    files = list(args.config)
    cfgs = [load(argparse.Namespace(**dict(vars(args), config=f))) for f in files]
    if len(cfgs) == 1:
        return cfgs
    seen: dict[int, str] = {}
    for f, cfg in zip(files, cfgs):
        d = cfg.drive
        if d.kind != "canopen":
            raise BadInput(f"{f}: drive.kind {d.kind!r}: several drive files run as CANopen "
                           "nodes of one bus only (drive.kind canopen)")
        if d.bus != cfgs[0].drive.bus:
            raise BadInput(f"{f}: drive.bus differs from {files[0]}'s: the nodes of one servo "
                           "process share one bus (equal drive.bus sections)")
        if d.node_id in seen:
            raise BadInput(f"{f}: drive.node_id {d.node_id} is {seen[d.node_id]}'s too: each "
                           "node on the bus needs its own")
        seen[d.node_id] = f
    return cfgs


def run(args) -> int:
    cfgs = _load_all(args)
    cfg = cfgs[0]
    kind = cfg.drive.kind
    rt = cfg.realtime
    if rt.priority or rt.cpu >= 0 or rt.lock_memory:
        from hil.rtsched import apply_realtime_settings

        for warning in apply_realtime_settings(rt.priority, rt.cpu, rt.lock_memory):
            print(f"warning: {warning}", flush=True)
    if kind == "canopen":
        return _run_canopen(args, cfgs)
    if kind == "serial":
        return _run_serial(cfg)
    raise BadInput(f"drive.kind {kind!r}: the virtual servo runs as a canopen node or serial endpoint")


def _plant(cfg):
    from virtual_servo.plant import plant_from_config

    return plant_from_config(cfg.plant, cfg.sample_time_s, cfg.seed)


def _serve_nodes(cfgs, buses=None) -> int:
    """The node of each ``cfg.drive`` on its bus of ``buses``, or on a bus object opened from
    its ``drive.bus`` (one per node: each reads every frame of the bus)."""
    from drivers.protocol.can_bus import bus_description, open_bus
    from drivers.protocol.drive import DriveError
    from virtual_servo.canopen_node import ServoSpec, run_servos

    own = buses is None
    opened: list = []
    try:
        if own:
            for cfg in cfgs:
                try:
                    opened.append(open_bus(cfg.drive.bus))
                except DriveError as exc:  # the bus cannot be opened (no hub, no interface)
                    eprint(f"hil servo: {exc}")
                    return EXIT_INTERNAL
            buses = opened
        specs = [ServoSpec(bus, c.drive.node_id, _plant(c), c.sample_time_s,
                           c.drive.rated_force_N, c.drive.counts_per_m,
                           c.drive.heartbeat_period_s, bus_description(c.drive.bus))
                 for c, bus in zip(cfgs, buses)]
        return run_servos(specs)
    finally:
        for bus in opened:
            try:
                bus.shutdown()
            except Exception as exc:  # noqa: BLE001 - a dead bus
                eprint(f"hil servo: bus shutdown failed: {exc}")


def _run_canopen(args, cfgs) -> int:
    import dataclasses

    cfg = cfgs[0]
    if not args.hub:
        return _serve_nodes(cfgs)
    from virtual_servo.hub import CanHub, HubAddressError

    opts = cfg.drive.bus.options
    port = args.hub_port if args.hub_port is not None else int(opts.get("port", 29536))
    try:
        hub = CanHub(host=opts.get("host", "127.0.0.1"), port=port).start()
    except HubAddressError as exc:
        raise BadInput(f"--hub: {exc}") from None
    try:
        host, hport = hub.address
        print(f"hub listening on {host}:{hport}", flush=True)
        if cfg.drive.bus.interface == "socketcand":
            bus_cfg = dataclasses.replace(cfg.drive.bus, options=dict(opts, host=host, port=hport))
            cfgs = [dataclasses.replace(c, drive=dataclasses.replace(c.drive, bus=bus_cfg))
                    for c in cfgs]
            # the nodes in the hub's thread, no TCP: one attachment each
            buses = [hub.attach(bus_cfg.channel) for _ in cfgs]
            try:
                return _serve_nodes(cfgs, buses)
            finally:
                for bus in buses:
                    bus.shutdown()
        return _serve_nodes(cfgs)
    finally:
        hub.stop()


def _run_serial(cfg) -> int:
    from virtual_servo.serial_endpoint import run_serial_servo

    d = cfg.drive
    ready: list[object] = []
    try:
        return run_serial_servo(d.port, _plant(cfg), cfg.sample_time_s, d.rated_force_N,
                                d.counts_per_m, heartbeat_period_s=d.heartbeat_period_s,
                                ready_callback=ready.append)
    except (ValueError, OSError) as exc:
        if ready:
            raise
        # refused before it was up: the port spec (a non-loopback host, a port in use)
        raise BadInput(f"drive.port {d.port!r}: {exc}") from None
