"""``hil robot ROBOT.yaml --listen udp://HOST:PORT``: the robot node of a split loop (or
``--listen zenoh+tcp://HOST:PORT[/PREFIX]`` for the zenoh transport). Given a bilateral
scenario, the node runs its slave drive and the slave's half of the bilateral law
(:mod:`hil.node.bilateral_robot`); its master runs the same scenario."""
from __future__ import annotations

from hil.cli.common import BadInput, add_config_args, eprint, load


def register(sub) -> None:
    p = sub.add_parser("robot", help="run the robot node (drive, DOB/RFOB, safety) for a "
                                     "master across a UDP or zenoh link; given a bilateral "
                                     "scenario, its slave drive and the slave's half of the "
                                     "law")
    add_config_args(p, "ROBOT.yaml")
    p.add_argument("--listen", metavar="ADDRESS", default="udp://127.0.0.1:47000",
                   help="address to serve: udp://HOST:PORT or zenoh+tcp://HOST:PORT[/PREFIX] "
                        "(default udp://127.0.0.1:47000; port 0: any); "
                        "off loopback only with --key-file")
    p.add_argument("--key-file", metavar="FILE", help="pre-shared key (16 bytes or more)")
    p.add_argument("--drive", metavar="DRIVE.yaml",
                   help="use the drive (and plant) of this YAML instead of the file's")
    p.add_argument("--out", metavar="DIR", help="write robot.csv and robot.json here")
    p.add_argument("--watchdog-cycles", type=int, metavar="N",
                   help="cycles without a fresh command before the drive is disabled "
                        "(default safety.watchdog_cycles)")
    p.add_argument("--wait", type=float, metavar="S",
                   help="give up when no master has come within S seconds (default: wait)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.cli.bilateral_run import load_if_bilateral
    from hil.link.protocol import KeyError_, read_key_file
    from hil.link.udp import AddressError
    from hil.node.robot import RobotNode

    if args.watchdog_cycles is not None and args.watchdog_cycles < 2:
        raise BadInput(f"--watchdog-cycles {args.watchdog_cycles}: must be >= 2")
    # a bilateral scenario: its slave drive and the slave's half of the law
    loaded = load_if_bilateral(args)
    cfg = loaded.slave if loaded is not None else load(args, drive_file=args.drive)
    try:
        psk = read_key_file(args.key_file) if args.key_file else b""
        kw = {"out_dir": args.out, "watchdog_cycles": args.watchdog_cycles,
              "wait_s": args.wait, "handle_signals": True}
        if loaded is not None:
            from hil.node.bilateral_robot import BilateralRobotNode

            node: RobotNode = BilateralRobotNode(loaded, args.listen, psk, **kw)
        else:
            node = RobotNode(cfg, args.listen, psk, **kw)
    except (AddressError, KeyError_, OSError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    print(f"robot node listening on {node.address} ({node.drive.kind} drive, "
          f"{cfg.sample_time_s * 1e3:g} ms, watchdog {node.watchdog} cycles)", flush=True)
    result = node.run()
    print(f"robot node: {result.outcome}" + (f" ({result.stop_reason})" if result.stop_reason
                                             else ""), flush=True)
    if result.outcome == "error":
        eprint(f"hil robot: error: {result.stop_reason}")
    return result.exit_code
