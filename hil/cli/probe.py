"""``hil probe DRIVE.yaml``: read what a session needs from a drive, never enable it.

Exit codes: 0 a session could run with this drive file, 3 it cannot (the reasons are printed;
a drive that does not answer is one), 2 a bad config.
"""
from __future__ import annotations

import os
from pathlib import Path

from hil.cli.common import EXIT_OK, EXIT_SAFETY, BadInput, add_config_args, load


def register(sub) -> None:
    p = sub.add_parser("probe", help="read a drive's identity, modes and PDO mapping (never "
                                     "enables it); exit 0 usable, 3 not")
    add_config_args(p, "DRIVE.yaml")
    p.set_defaults(func=run)


def run(args) -> int:
    _refuse_bilateral(args.config)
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
    print(rep.text())
    return EXIT_OK if rep.runnable else EXIT_SAFETY


def _refuse_bilateral(config: str) -> None:
    """A bilateral scenario names two drive files: say which to probe, one at a time."""
    from hil.bilateral import is_bilateral
    from hil.config import ConfigError, _read_with_includes
    from hil.scenarios import resolve

    try:
        path = Path(resolve(config))
        data = _read_with_includes(path)
    except (FileNotFoundError, ConfigError):
        return  # load() says what is wrong with it
    if not is_bilateral(data):
        return
    drives = data.get("drives")
    if not isinstance(drives, dict):
        drives = {}
    files = [os.path.normpath(f if os.path.isabs(f) else path.parent / f)
             for f in (drives.get("master"), drives.get("slave")) if isinstance(f, str)]
    hint = ("; probe each drive file: " + ", ".join(f"hil probe {f}" for f in files)
            if files else "; probe each of its drive files (drives.master, drives.slave)")
    raise BadInput(f"{path} is a bilateral scenario (two drives){hint}")
