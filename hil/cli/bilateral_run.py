"""``hil run`` / ``hil check`` of a bilateral scenario (one with ``drives``, ``operator`` or
``bilateral``): the two-axis session of :mod:`hil.bilateral_session`."""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import BadInput, check_buses, open_hint, session_exit
from hil.config import ConfigError
from hil.scenarios import resolve


def load_if_bilateral(args):
    """The LoadedBilateral of ``args.config``, or None for a single-axis scenario."""
    from hil.bilateral import load_bilateral, scenario_is_bilateral

    try:
        path = resolve(args.config)
    except FileNotFoundError:
        return None  # the single-axis path reports it
    if not path.is_file() or not scenario_is_bilateral(path):
        return None
    if getattr(args, "drive", None):
        raise BadInput("--drive: a bilateral scenario names its two drive files in "
                       "drives: {master: FILE, slave: FILE}")
    extra = ["clock=realtime"] if getattr(args, "realtime", False) else []
    try:
        return load_bilateral(path, [cwd_paths(o) for o in args.overrides] + extra)
    except ConfigError as exc:
        raise BadInput(str(exc)) from None


def cwd_paths(override: str) -> str:
    """``--set drives.ROLE=FILE`` (or ``drives={master: A, slave: B}``) with each relative
    FILE made absolute from the working directory: every path on the command line is
    relative to the working directory (``--drive`` too), every path in a YAML file to that
    file's folder."""
    import json

    from hil.config import parse_override

    try:
        parts, value = parse_override(override)
    except ConfigError:
        return override  # the loader says what is wrong with it
    if parts == ["drives"] and isinstance(value, dict):
        files = dict(value)
    elif len(parts) == 2 and parts[0] == "drives" and isinstance(value, str):
        files = {parts[1]: value}
    else:
        return override
    if not any(isinstance(v, str) and v and not Path(v).is_absolute() for v in files.values()):
        return override
    absolute = {k: str(Path(v).absolute()) if isinstance(v, str) and v else v
                for k, v in files.items()}
    # JSON is YAML: the values read back as written
    if parts == ["drives"]:
        return "drives=" + json.dumps(absolute)
    return f"drives.{parts[1]}={json.dumps(absolute[parts[1]])}"


def maybe_check(args) -> int | None:
    loaded = load_if_bilateral(args)
    if loaded is None:
        return None
    c = loaded.cfg
    print(f"ok: {c.name}: bilateral {c.bilateral.architecture}, compensation "
          f"{c.bilateral.compensation}, {loaded.master.drive.kind}/{loaded.slave.drive.kind} "
          f"drives, {c.duration_s:g} s at {c.sample_time_s * 1e3:g} ms ({c.cycles} cycles, "
          f"{c.clock})")
    return 0


def _drive_file(loaded, role: str) -> str:
    """The drive file of ``role`` as the scenario names it (relative to the scenario's
    folder), for messages."""
    raw = str(getattr(loaded.cfg.drives, role))
    p = Path(raw)
    return str(p if p.is_absolute() or not loaded.source else Path(loaded.source).parent / p)


def can_logs(loaded, path: str) -> dict[str, str]:
    """``--can-log FILE`` of a bilateral run: one log per CANopen drive, FILE with the role
    before its format suffix (``frames.asc`` -> ``frames.master.asc``, ``frames.slave.asc``)."""
    from hil.cli.run import check_can_log

    kinds = {"master": loaded.master.drive.kind, "slave": loaded.slave.drive.kind}
    roles = [r for r, k in kinds.items() if k == "canopen"]
    if not roles:
        raise BadInput(f"--can-log: logs the frames of CANopen drives; this scenario has none "
                       f"(master: {kinds['master']}, slave: {kinds['slave']})")
    p = Path(path)
    suffix = "".join(p.suffixes[-2:]) if p.suffix.lower() == ".gz" else p.suffix
    stem = p.name[:len(p.name) - len(suffix)] if suffix else p.name
    logs = {r: str(p.with_name(f"{stem}.{r}{suffix}")) for r in roles}
    for log in logs.values():
        check_can_log(log)
    return logs


def _run_split(loaded, args, out: Path, logs: dict):
    """The master node of a split bilateral loop (the slave at a robot node across the
    link)."""
    from hil.link.protocol import KeyError_
    from hil.link.udp import AddressError
    from hil.node.bilateral_master import run_bilateral_split
    from hil.session import open_drive

    if getattr(args, "live", None) is not None:
        raise BadInput("--live: not yet for a split bilateral loop (link.transport "
                       f"{loaded.cfg.link.transport}); run it in one process to watch it")
    try:
        kw = {"can_log": logs["master"]} if "master" in logs else {}
        return run_bilateral_split(loaded, out, drive=open_drive(loaded.master, **kw),
                                   handle_signals=True)
    except (AddressError, KeyError_, ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None


def maybe_run(args) -> int | None:
    """Run a bilateral scenario and return the exit code; None when it is not one."""
    loaded = load_if_bilateral(args)
    if loaded is None:
        return None
    from hil.bilateral_session import open_axes, plot_bilateral, run_bilateral
    from hil.cli.run import default_out, prepare_out, print_link, start_live

    logs = can_logs(loaded, args.can_log) if getattr(args, "can_log", None) else {}
    out = Path(args.out) if args.out else default_out(loaded.name)
    check_buses({f"drives.{role}": (getattr(loaded, role).drive,
                                    _drive_file(loaded, role)) for role in ("master", "slave")})
    prepare_out(out, args.force)
    if loaded.cfg.link.transport != "emulated":
        res = _run_split(loaded, args, out, logs)
    else:
        live = start_live(args, loaded.name)
        try:
            res = run_bilateral(loaded, out, drives=open_axes(loaded, logs),
                                handle_signals=True, live=live)
        except (ValueError, OSError) as exc:  # a drive that cannot be built (its port, ...)
            raise BadInput(str(exc)) from None
        finally:
            if live is not None:
                live.close()
    m = res.summary["metrics"]
    print(f"{loaded.name}: {res.outcome}" + (f" ({res.stop_reason})" if res.stop_reason else ""))

    def mm(key: str) -> str:
        v = m.get(key)
        return "-" if v is None else f"{v * 1e3:.3f} mm"

    def fmt(key: str, unit: str = "") -> str:
        v = m.get(key)
        return "-" if v is None else f"{v:.3g}{unit}"

    print(f"  cycles {m['cycles']}  simulated {m['simulated_s']:.3f} s  wall {m['wall_s']:.3f} s")
    print(f"  position error rms {mm('position_error_rms_m')} max {mm('position_error_max_m')}; "
          f"penetration {mm('max_penetration_m')}; peak contact {fmt('peak_contact_force_N', ' N')}")
    if loaded.cfg.bilateral.architecture == "force":
        print(f"  true contact force from the ramp's end: rms error "
              f"{fmt('contact_force_error_rel')} of the set-point, overshoot "
              f"{fmt('contact_force_overshoot')}, settling {fmt('contact_force_settling_s', ' s')}")
    else:
        print(f"  force tracking (felt vs true wall force, best shift) rms "
              f"{fmt('force_tracking_rms_N', ' N')} ({fmt('force_tracking_rel_rms')} of the "
              f"wall force's rms); felt stiffness {fmt('felt_stiffness_N_per_m', ' N/m')} "
              f"({fmt('felt_stiffness_ratio')} of the wall's)")
    arming = res.summary["arming"]
    if arming.get("exchange_median_s") is not None:
        print(f"  arming: {arming['cycles']} cycles, both exchanges median "
              f"{arming['exchange_median_s'] * 1e6:.0f} us, p99 "
              f"{arming['exchange_p99_s'] * 1e6:.0f} us")
    print_link(res.summary)
    t = res.summary["timing"]
    if loaded.cfg.clock == "realtime" and t.get("lateness_p99_s") is not None:
        print(f"  lateness median {t['lateness_median_s'] * 1e6:.0f} us, p99 "
              f"{t['lateness_p99_s'] * 1e6:.0f} us, max {t['lateness_max_s'] * 1e6:.0f} us, "
              f"missed cycles {t['missed_cycles']}")
    from hil.recorder import SAMPLES_FILE

    print(f"  recording: {out / SAMPLES_FILE[loaded.cfg.recording.format]}")
    print(f"  summary:   {out / 'run.json'}")
    for role, log in logs.items():
        print(f"  CAN log:   {log} ({role})")
    if loaded.cfg.recording.plots and not args.no_plots and res.rec.size:
        files = plot_bilateral(out)
        print("  plots:     " + "\n             ".join(str(f) for f in files))
    code = session_exit("run", res.outcome, res.stop_reason, res.exit_code)
    open_hint({f"drives.{role}": (getattr(loaded, role).drive, _drive_file(loaded, role))
               for role in ("master", "slave")}, res.outcome, int(m["cycles"]))
    return code
