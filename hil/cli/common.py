"""Argument helpers shared by the ``hil`` verbs."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from hil.config import ConfigError, RunConfig, load_config
from hil.scenarios import resolve

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_SAFETY = 3


class BadInput(Exception):
    """Raised by verbs for user errors: printed without a traceback, exit code 2."""


#: the rule for paths, said in every verb's --help
PATHS_RULE = ("paths on the command line are relative to the working directory, paths inside a "
              "YAML file to that file's folder")


def add_config_args(p: argparse.ArgumentParser, what: str = "SCENARIO|FILE") -> None:
    if what == "DRIVE.yaml":
        text = ("drive YAML file (configs/drives/*.yaml; a scenario file works too: its drive "
                "is used)")
    else:
        text = "built-in scenario name (see `hil scenarios`) or YAML file"
    p.add_argument("config", metavar=what, help=text)
    example = "drive.node_id=6" if what == "DRIVE.yaml" else "controller.kp=400"
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help=f"override a config key, e.g. --set {example} (repeatable); "
                        "a path given here (drives.master=FILE, link.round_trip.file=FILE) is "
                        "relative to the working directory")
    p.epilog = f"Paths: {PATHS_RULE}."


def load(args: argparse.Namespace, extra: list[str] | None = None,
         drive_file: str | None = None) -> RunConfig:
    try:
        path = resolve(args.config)
    except FileNotFoundError as exc:
        raise BadInput(str(exc)) from None
    if drive_file is not None and not Path(drive_file).is_file():
        what = "not a regular file" if Path(drive_file).exists() else "file not found"
        raise BadInput(f"--drive: {what}: {drive_file}")
    try:
        return load_config(path, list(args.overrides) + list(extra or []), drive_file=drive_file)
    except ConfigError as exc:
        raise BadInput(str(exc)) from None


def check_buses(drives: dict[str, tuple[object, str | None]]) -> None:
    """Before anything is written: each CAN hub the drives need answers (BadInput naming the
    hub and how to start it otherwise). ``drives``: {what: (drive section, drive file or
    None)}."""
    from drivers.protocol.can_bus import check_reachable
    from drivers.protocol.drive import DriveTimeout

    for what, (drive, drive_file) in drives.items():
        if getattr(drive, "kind", None) != "canopen":
            continue
        try:
            check_reachable(drive.bus)  # type: ignore[attr-defined]
        except DriveTimeout as exc:
            text = str(exc).replace("DRIVE.yaml", drive_file) if drive_file else str(exc)
            raise BadInput(f"{what}: {text}") from None


def open_hint(drives: dict[str, tuple[object, str | None]], outcome: str, cycles: int) -> None:
    """After a run whose drive never opened (an error, no cycle) on a socketcand bus or a
    serial ``socket://`` port: the hint to start the virtual servo there (a hub may be up with
    no servo node on it)."""
    from drivers.protocol.can_bus import HUB_HINT

    if outcome != "error" or cycles:
        return
    for what, (drive, drive_file) in drives.items():
        bus = getattr(drive, "bus", None)
        name = drive_file or "DRIVE.yaml"
        if getattr(drive, "kind", None) == "canopen" and getattr(bus, "interface", "") == \
                "socketcand":
            eprint(f"hint: {what}: for the virtual servo on this hub, "
                   f"{HUB_HINT.replace('DRIVE.yaml', name)}")
            return
        if getattr(drive, "kind", None) == "serial" and \
                str(getattr(drive, "port", "")).startswith("socket://"):
            eprint(f"hint: {what}: for the virtual servo on this port, start it first, in "
                   f"another terminal: `hil servo {name}`")
            return


def session_exit(verb: str, outcome: str, stop_reason: str, exit_code: int) -> int:
    """The CLI exit code of a finished session (an error also said on stderr)."""
    if outcome == "error":
        eprint(f"hil {verb}: error: {stop_reason}")
        return EXIT_INTERNAL
    if outcome == "safety_stop":
        return EXIT_SAFETY
    return exit_code


def eprint(*a: object) -> None:
    print(*a, file=sys.stderr)


def run_on_recordings(call, first_path: str, errors: tuple[type[Exception], ...]):
    """Run ``call()`` (a verb's work on recordings on disk, returning ``(result, warnings)``):
    ``errors`` and an ``OSError`` become BadInput naming the file (``first_path`` where the
    error names none); each warning is printed to stderr. Returns the result."""
    try:
        result, warnings = call()
    except errors as exc:
        raise BadInput(str(exc)) from None
    except OSError as exc:
        raise BadInput(f"{exc.filename or first_path}: {exc.strerror or exc}") from None
    for w in warnings:
        eprint(f"warning: {w}")
    return result


def refuse_bilateral(config: str, verb: str) -> None:
    """BadInput for a bilateral scenario given to a verb that takes one drive (``hil probe``,
    ``hil identify``): it names two drive files, to give one at a time."""
    from hil.bilateral import is_bilateral
    from hil.config import ConfigError, _read_with_includes

    try:
        path = Path(resolve(config))
        data = _read_with_includes(path)
    except (OSError, ValueError, ConfigError):
        return  # load() says what is wrong with it
    if not is_bilateral(data):
        return
    drives = data.get("drives")
    if not isinstance(drives, dict):
        drives = {}
    files = [os.path.normpath(f if os.path.isabs(f) else path.parent / f)
             for f in (drives.get("master"), drives.get("slave")) if isinstance(f, str)]
    hint = ("; give one drive file at a time: " + ", ".join(f"hil {verb} {f}" for f in files)
            if files else "; give one of its drive files (drives.master, drives.slave) at a time")
    raise BadInput(f"{path} is a bilateral scenario (two drives){hint}")
