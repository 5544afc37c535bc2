"""``hil probe DRIVE.yaml``: read what a session needs from a drive, never enable it.

Exit codes: 0 a session could run with this drive file, 3 it cannot (the reasons are printed;
a drive that does not answer is one), 2 a bad config.
"""
from __future__ import annotations

from hil.cli.common import EXIT_OK, EXIT_SAFETY, add_config_args, load, refuse_bilateral


def register(sub) -> None:
    p = sub.add_parser("probe", help="read a drive's identity, modes and PDO mapping (never "
                                     "enables it); exit 0 usable, 3 not")
    add_config_args(p, "DRIVE.yaml")
    p.set_defaults(func=run)


def run(args) -> int:
    refuse_bilateral(args.config, "probe")
    cfg = load(args)
    if cfg.drive.kind == "direct":
        print("probe: drive.kind is direct (the plant in this process): nothing to probe")
        return EXIT_OK
    from drivers.cia402_drive import Cia402Drive
    from drivers.probe import probe
    from hil.session import open_drive

    drive = open_drive(cfg)
    assert isinstance(drive, Cia402Drive)
    rep = probe(drive, pdo_mode=getattr(cfg.drive, "pdo", "keep"))
    # the hint of an unreachable hub (drivers.protocol.can_bus.HUB_HINT) with this file's name
    print(rep.text().replace("hil servo DRIVE.yaml", f"hil servo {args.config}"))
    return EXIT_OK if rep.runnable else EXIT_SAFETY

