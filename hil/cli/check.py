"""``hil check FILE``: validate a config without running it (a scenario, or a drive file)."""
from __future__ import annotations

from hil.cli.common import BadInput, add_config_args, load

#: the top-level keys a drive file may hold (a bilateral scenario's drives: accept these only;
#: a single-axis drive file may also name the drive's cycle, sample_time_s)
DRIVE_FILE_KEYS = frozenset({"drive", "plant", "robot", "safety", "description", "name",
                             "sample_time_s"})


def register(sub) -> None:
    p = sub.add_parser("check", help="validate a scenario or drive YAML without running")
    add_config_args(p)
    p.add_argument("--drive", metavar="DRIVE.yaml",
                   help="check with the drive (and plant) of this YAML instead of the scenario's "
                        "(relative to the working directory)")
    p.set_defaults(func=run)


def is_drive_file(path) -> bool:
    """A YAML file (after its includes) that holds a drive, plant, robot or safety section and
    nothing a scenario adds (link, controller, trajectory, ...)."""
    from hil.config import ConfigError, _read_with_includes

    try:
        data = _read_with_includes(path)
    except ConfigError:
        return False  # the scenario path reports it
    return (isinstance(data, dict) and bool(data) and set(data) <= DRIVE_FILE_KEYS
            and bool(set(data) & {"drive", "plant"}))


def drive_text(d) -> str:
    """The drive section in words: backend and link."""
    if d.kind == "canopen":
        from drivers.protocol.can_bus import bus_description

        where = f"canopen drive, CANopen node {d.node_id} on {bus_description(d.bus)}"
    elif d.kind == "serial":
        where = f"serial drive on {d.port}"
    else:
        return "direct drive (the plant in this process)"
    return where + (", virtual servo in this process" if d.virtual_servo == "inprocess" else "")


def run(args) -> int:
    from hil.cli.bilateral_run import maybe_check
    from hil.scenarios import resolve

    bilateral = maybe_check(args)  # a two-axis scenario (drives: {master, slave})
    if bilateral is not None:
        return bilateral
    try:
        path = resolve(args.config)
    except FileNotFoundError:
        path = None  # load() says it
    if path is not None and path.is_file() and is_drive_file(path):
        if args.drive:
            raise BadInput(f"--drive: {args.config} is itself a drive file; check one at a time")
        cfg = load(args)
        s = cfg.safety
        print(f"ok: drive file {path}: {drive_text(cfg.drive)}; force limit "
              f"{s.force_limit_N:g} N, soft limits [{s.min_position_m:g}, {s.max_position_m:g}] m"
              f"; usable with --drive (single axis) or in drives: (bilateral)")
        return 0
    cfg = load(args, drive_file=args.drive)
    print(f"ok: {cfg.name}: {cfg.controller.kind} controller, {cfg.drive.kind} drive, "
          f"{cfg.duration_s:g} s at {cfg.sample_time_s * 1e3:g} ms ({cfg.cycles} cycles)")
    return 0
