"""``hil run SCENARIO|FILE``: run a HIL session and write its recording and plots."""
from __future__ import annotations

import os
import time
from pathlib import Path

from hil.cli.common import (
    BadInput,
    add_config_args,
    check_buses,
    load,
    open_hint,
    session_exit,
)

#: what a recording directory holds; ``--force`` removes exactly these before a new run
RECORDING_FILES = ("samples.csv", "diagnostics.csv", "samples.parquet", "diagnostics.parquet",
                   "samples.mcap", "report.html", "run.json", "run.json.tmp")
RUNS_DIR = Path("runs")
#: what marks a sweep's results directory (hil.sweep), which a run never writes into
SWEEP_FILES = ("sweep.json", "results.csv", "results.parquet")


def register(sub) -> None:
    p = sub.add_parser("run", help="run a session (scenario name or YAML file)")
    add_config_args(p)
    p.add_argument("--out", metavar="DIR", help="recording directory (default runs/NAME-TIME)")
    p.add_argument("--force", action="store_true",
                   help="replace the recording already in --out (never done without it, "
                        "but for the record of a run that ran no cycle)")
    p.add_argument("--drive", metavar="DRIVE.yaml",
                   help="use the drive (and plant) of this YAML instead of the scenario's "
                        "(relative to the working directory)")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--can-log", metavar="FILE",
                   help="log the CAN frames of a canopen drive (" + " ".join(sorted(can_log_suffixes()))
                   + ", or .gz); a bilateral run writes one per CANopen drive, "
                     "FILE with .master/.slave before its suffix")
    p.add_argument("--live", nargs="?", const="", default=None, metavar="ADDR",
                   help="publish the session while it runs (Foxglove WebSocket) on ADDR "
                        "(HOST[:PORT]; default 127.0.0.1 and a free port, printed)")
    p.add_argument("--live-rate", type=float, default=None, metavar="HZ",
                   help="rows a second of session time the live view sends (default 50)")
    p.add_argument("--live-allow-remote", action="store_true",
                   help="let --live listen on an address other than loopback")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress line, errors only in the log")
    p.set_defaults(func=run)


#: writers of python-can that need a package of their own: (suffix, module)
_WRITER_NEEDS = ((".mf4", "asammdf"),)


def can_log_suffixes() -> set[str]:
    """File suffixes python-can's ``can.Logger`` writes here (a writer whose package is not
    installed, as .mf4 without asammdf, left out)."""
    import importlib.util

    try:
        from can.io.logger import MESSAGE_WRITERS
    except ImportError:  # python-can without the table: the formats it always had
        return {".asc", ".blf", ".csv", ".db", ".log", ".trc", ".txt"}
    missing = {suffix for suffix, module in _WRITER_NEEDS
               if importlib.util.find_spec(module) is None}
    return set(MESSAGE_WRITERS) - missing


def default_out(name: str) -> Path:
    """``runs/NAME-TIME``, refused if it would not lie inside ``runs/``."""
    out = RUNS_DIR / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"
    if out.resolve().parent != RUNS_DIR.resolve():
        raise BadInput(f"name {name!r}: the default recording directory {out} would lie outside "
                       f"{RUNS_DIR}/; give a plain name or --out")
    return out


def prepare_out(out: Path, force: bool) -> None:
    """Make sure ``out`` can take a new recording: a writable directory holding none yet
    (with ``force``, the old recording's files are removed, nothing else)."""
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a directory")
    sweep = [f for f in SWEEP_FILES if (out / f).exists()]
    if sweep:  # --force or not: a recording would sit among a sweep's results
        raise BadInput(f"--out {out}: is a sweep's results directory ({', '.join(sweep)}); "
                       f"choose another directory")
    old = [f for f in RECORDING_FILES if (out / f).exists()]
    old += [p.name for p in out.glob("*.png")] if out.is_dir() else []
    if old and not force and not never_ran(out):
        raise BadInput(f"--out {out}: already holds a recording ({', '.join(sorted(old))}); "
                       f"choose another directory or add --force to replace it")
    try:
        out.mkdir(parents=True, exist_ok=True)
        for f in old:
            (out / f).unlink()
        probe = out / ".hil-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise BadInput(f"--out {out}: cannot write there: {exc.strerror or exc}") from None


def never_ran(out: Path) -> bool:
    """The recording in ``out`` is that of a run that ran no cycle (its drive never opened, or
    it was refused in arming): its run.json says so. Such a record holds nothing to lose and is
    replaced without ``--force``."""
    import json

    try:
        meta = json.loads((out / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    metrics = meta.get("metrics") if isinstance(meta, dict) else None
    return isinstance(metrics, dict) and metrics.get("cycles") == 0


def check_can_log(path: str) -> None:
    """A ``--can-log`` file python-can can write, in a directory that exists and is writable."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    fmt = suffixes[-2] if suffixes[-1:] == [".gz"] and len(suffixes) >= 2 else (
        suffixes[-1] if suffixes else "")
    known = can_log_suffixes()
    needs = dict(_WRITER_NEEDS)
    if fmt not in known and fmt in needs:
        raise BadInput(f"--can-log {path}: python-can writes {fmt} only with {needs[fmt]} "
                       f"installed (pip install 'python-can[{fmt[1:]}]'); or use one of "
                       f"{', '.join(sorted(known))}")
    if fmt not in known:
        raise BadInput(f"--can-log {path}: unknown log format {fmt or '(no suffix)'!r}; "
                       f"python-can writes {', '.join(sorted(known))} (optionally .gz)")
    parent = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise BadInput(f"--can-log {path}: is a directory")
    if not parent.is_dir():
        raise BadInput(f"--can-log {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise BadInput(f"--can-log {path}: not writable")
    _try_writer(path, fmt + (".gz" if suffixes[-1:] == [".gz"] else ""))


def _try_writer(path: str, suffix: str) -> None:
    """Open and stop python-can's writer for ``suffix`` on a scratch file, so that a format
    it cannot write here is refused before any session opens (not after, with an empty
    recording)."""
    import tempfile

    import can

    with tempfile.TemporaryDirectory(prefix="hil-can-log-") as tmp:
        try:
            can.Logger(str(Path(tmp) / f"probe{suffix}")).stop()
        except Exception as exc:  # noqa: BLE001 (any refusal of the writer is the user's to see)
            raise BadInput(f"--can-log {path}: python-can cannot write {suffix} here: "
                           f"{exc}") from None


def run_master(cfg, args, out: Path) -> int:
    """The master node of a split loop: the robot side is a robot node across the link."""
    from hil.link.protocol import KeyError_
    from hil.link.udp import AddressError
    from hil.node.master import MasterSession

    try:
        session = MasterSession(cfg, out_dir=out, progress=not args.quiet,
                                status=not args.quiet, handle_signals=True)
    except (AddressError, KeyError_, OSError) as exc:
        raise BadInput(str(exc)) from None
    result = session.run()
    report(cfg, result, out)
    print_link(result.summary)
    return session_exit("run", result.outcome, result.stop_reason, result.exit_code)


def print_link(summary: dict) -> None:
    """The link line of a split run's report (run.json ``link``), when it measured one."""
    link = summary.get("link", {})
    if link.get("link_rtt_median_s") is not None:
        tr = link["transport"]
        print(f"  link: round trip median {link['link_rtt_median_s'] * 1e6:.0f} us, p99 "
              f"{link['link_rtt_p99_s'] * 1e6:.0f} us (echo, real part); delivered "
              f"{tr['delivered']}, superseded {tr['superseded']}, reordered {tr['reordered']}, "
              f"late {tr['late']}, forged {tr['forged']}")


def start_live(args, name: str):
    """The live view ``--live`` asks for (started, its address printed), or None."""
    if args.live is None:
        if args.live_rate is not None or args.live_allow_remote:
            raise BadInput("--live-rate and --live-allow-remote go with --live")
        return None
    from hil.outputs.live import DEFAULT_RATE_HZ, LiveError, LiveView, parse_address

    try:
        live = LiveView(parse_address(args.live),
                        DEFAULT_RATE_HZ if args.live_rate is None else args.live_rate,
                        allow_remote=args.live_allow_remote, name=name)
    except LiveError as exc:
        raise BadInput(str(exc)) from None
    print(f"live view: {live.url} (Foxglove: Open connection, Foxglove WebSocket; "
          f"{live.rate_hz:g} Hz)", flush=True)
    return live


def run(args) -> int:
    from hil.cli.bilateral_run import maybe_run

    bilateral = maybe_run(args)  # a two-axis scenario (drives: {master, slave})
    if bilateral is not None:
        return bilateral
    return _run_single(args)


def _run_single(args) -> int:
    from hil.session import Session

    extra = ["clock=realtime"] if args.realtime else []
    cfg = load(args, extra, drive_file=args.drive)
    out = Path(args.out) if args.out else default_out(cfg.name)
    kwargs = {}
    if args.can_log:
        if cfg.drive.kind != "canopen":
            raise BadInput(f"--can-log: logs the frames of a canopen drive; this drive is "
                           f"{cfg.drive.kind}")
        check_can_log(args.can_log)
        kwargs["can_log"] = args.can_log
    check_buses({"drive": (cfg.drive, args.drive)})
    prepare_out(out, args.force)
    if cfg.link.transport != "emulated":
        return run_master(cfg, args, out)
    live = start_live(args, cfg.name)
    try:
        try:
            session = Session(cfg, out_dir=out, progress=not args.quiet,
                              status=cfg.clock == "realtime" and not args.quiet,
                              handle_signals=True, drive_kwargs=kwargs, live=live)
        except (ValueError, OSError) as exc:
            raise BadInput(str(exc)) from None
        result = session.run()
    finally:
        if live is not None:
            live.close()
    report(cfg, result, out)
    cycles = int(result.summary["metrics"]["cycles"])
    if cfg.recording.plots and not args.no_plots and cycles:
        from hil.plots import plot_run

        files, _, _ = plot_run(out)
        print("  plots:     " + "\n             ".join(str(f) for f in files))
    code = session_exit("run", result.outcome, result.stop_reason, result.exit_code)
    open_hint({"drive": (cfg.drive, args.drive)}, result.outcome, cycles)
    return code


def tracking_lines(m: dict) -> list[str]:
    """The tracking figures, labelled (on the recorded position): first the shifted RMS the
    docs and results tables use (x against the reference delayed by the forward delay of the
    command being applied: the best a delayed loop can do), then the plain x - x_ref."""
    shifted, plain = m.get("tracking_rms_shifted_m"), m.get("tracking_rms_m")
    lines = []
    if shifted is not None:
        lines.append(f"tracking rms {shifted * 1e3:.3f} mm, shifted by the forward "
                     f"delay (as in the tables)")
    if plain is not None:
        lines.append(f"tracking rms {plain * 1e3:.3f} mm, unshifted (x - x_ref)")
    return lines


def report(cfg, result, out: Path) -> None:
    """The run's outcome and headline figures on stdout."""
    s = result.summary
    print(f"{cfg.name}: {result.outcome}" + (f" ({result.stop_reason})" if result.stop_reason else ""))
    m = s["metrics"]
    print(f"  cycles {m['cycles']}  simulated {m['simulated_s']:.3f} s  wall {m['wall_s']:.3f} s")
    for line in tracking_lines(m):
        print("  " + line)
    est = s.get("estimator", {})
    if est.get("rtt_est_rmse_s") is not None:
        print(f"  round-trip estimate rmse {est['rtt_est_rmse_s'] * 1e3:.2f} ms, first valid at "
              f"{est['first_valid_s']:.3f} s")
    arming = s.get("arming") or {}
    if arming.get("exchange_median_s") is not None:
        print(f"  arming: {arming['cycles']} cycles, round trip median "
              f"{arming['exchange_median_s'] * 1e6:.0f} us, p99 {arming['exchange_p99_s'] * 1e6:.0f} us")
    if cfg.clock == "realtime" and s.get("timing"):
        t = s["timing"]
        if t.get("lateness_p99_s") is not None:  # none when no cycle ran on the wall clock
            print(f"  lateness median {t['lateness_median_s'] * 1e6:.0f} us, p99 "
                  f"{t['lateness_p99_s'] * 1e6:.0f} us, max {t['lateness_max_s'] * 1e6:.0f} us, "
                  f"missed cycles {t['missed_cycles']}")
    from hil.recorder import SAMPLES_FILE

    print(f"  recording: {out / SAMPLES_FILE[cfg.recording.format]}")
    print(f"  summary:   {out / 'run.json'}")
    lv = s.get("live")
    if lv:
        print(f"  live view: {lv['rows_published']} rows published, {lv['dropped_queue_full']} "
              f"dropped (queue full), {lv['dropped_behind']} dropped (faster than real time)")
