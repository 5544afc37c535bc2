"""``hil run SCENARIO|FILE``: run a HIL session and write its recording and plots."""
from __future__ import annotations

import os
import time
from pathlib import Path

from hil.cli.common import BadInput, add_config_args, load, session_exit

#: what a recording directory holds; ``--force`` removes exactly these before a new run
RECORDING_FILES = ("samples.csv", "diagnostics.csv", "samples.parquet", "diagnostics.parquet",
                   "samples.mcap", "report.html", "run.json", "run.json.tmp")
RUNS_DIR = Path("runs")


def register(sub) -> None:
    p = sub.add_parser("run", help="run a session (scenario name or YAML file)")
    add_config_args(p)
    p.add_argument("--out", metavar="DIR", help="recording directory (default runs/NAME-TIME)")
    p.add_argument("--force", action="store_true",
                   help="replace the recording already in --out (never done without it)")
    p.add_argument("--drive", metavar="DRIVE.yaml",
                   help="use the drive (and plant) of this YAML instead of the scenario's")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--can-log", metavar="FILE",
                   help="log CAN frames (" + " ".join(sorted(can_log_suffixes())) + ", or .gz)")
    p.add_argument("--live", nargs="?", const="", default=None, metavar="ADDR",
                   help="publish the session while it runs (Foxglove WebSocket) on ADDR "
                        "(HOST[:PORT]; default 127.0.0.1 and a free port, printed)")
    p.add_argument("--live-rate", type=float, default=None, metavar="HZ",
                   help="rows a second of session time the live view sends (default 50)")
    p.add_argument("--live-allow-remote", action="store_true",
                   help="let --live listen on an address other than loopback")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def can_log_suffixes() -> set[str]:
    """File suffixes python-can's ``can.Logger`` writes."""
    try:
        from can.io.logger import MESSAGE_WRITERS
    except ImportError:  # python-can without the table: the formats it always had
        return {".asc", ".blf", ".csv", ".db", ".log", ".trc", ".txt"}
    return set(MESSAGE_WRITERS)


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
    old = [f for f in RECORDING_FILES if (out / f).exists()]
    old += [p.name for p in out.glob("*.png")] if out.is_dir() else []
    if old and not force:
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


def check_can_log(path: str) -> None:
    """A ``--can-log`` file python-can can write, in a directory that exists and is writable."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    fmt = suffixes[-2] if suffixes[-1:] == [".gz"] and len(suffixes) >= 2 else (
        suffixes[-1] if suffixes else "")
    known = can_log_suffixes()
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
            raise BadInput("--can-log needs a canopen drive")
        check_can_log(args.can_log)
        kwargs["can_log"] = args.can_log
    prepare_out(out, args.force)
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
    if cfg.recording.plots and not args.no_plots:
        from hil.plots import plot_run

        files, _, _ = plot_run(out)
        print("  plots:     " + "\n             ".join(str(f) for f in files))
    return session_exit("run", result.outcome, result.stop_reason, result.exit_code)


def report(cfg, result, out: Path) -> None:
    """The run's outcome and headline figures on stdout."""
    s = result.summary
    print(f"{cfg.name}: {result.outcome}" + (f" ({result.stop_reason})" if result.stop_reason else ""))
    m = s["metrics"]
    rms = m.get("tracking_rms_m")
    print(f"  cycles {m['cycles']}  simulated {m['simulated_s']:.3f} s  wall {m['wall_s']:.3f} s"
          + (f"  tracking rms {rms * 1e3:.3f} mm" if rms is not None else ""))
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
        if "lateness_p99_s" in t:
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
