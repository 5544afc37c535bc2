"""``hil run SCENARIO|FILE``: run a HIL session and write its recording and plots."""
from __future__ import annotations

import time
from pathlib import Path

from hil.cli.common import EXIT_SAFETY, BadInput, add_config_args, eprint, load


def register(sub) -> None:
    p = sub.add_parser("run", help="run a session (scenario name or YAML file)")
    add_config_args(p)
    p.add_argument("--out", metavar="DIR", help="recording directory (default runs/NAME-TIME)")
    p.add_argument("--drive", metavar="DRIVE.yaml",
                   help="use the drive (and plant) of this YAML instead of the scenario's")
    p.add_argument("--realtime", action="store_true", help="run on the wall clock")
    p.add_argument("--can-log", metavar="FILE", help="log CAN frames (.asc .blf .log .csv)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.session import Session

    extra = ["clock=realtime"] if args.realtime else []
    cfg = load(args, extra, drive_file=args.drive)
    out = Path(args.out) if args.out else Path("runs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    kwargs = {}
    if args.can_log:
        if cfg.drive.kind != "canopen":
            raise BadInput("--can-log needs a canopen drive")
        kwargs["can_log"] = args.can_log
    try:
        session = Session(cfg, out_dir=out, progress=not args.quiet,
                          status=cfg.clock == "realtime" and not args.quiet,
                          handle_signals=True, drive_kwargs=kwargs)
    except (ValueError, OSError) as exc:
        raise BadInput(str(exc)) from None
    result = session.run()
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
    if cfg.clock == "realtime" and s.get("timing"):
        t = s["timing"]
        if "lateness_p99_s" in t:
            print(f"  lateness median {t['lateness_median_s'] * 1e6:.0f} us, p99 "
                  f"{t['lateness_p99_s'] * 1e6:.0f} us, max {t['lateness_max_s'] * 1e6:.0f} us, "
                  f"missed cycles {t['missed_cycles']}")
    print(f"  recording: {out / 'samples.csv'}")
    print(f"  summary:   {out / 'run.json'}")
    if cfg.recording.plots and not args.no_plots:
        from hil.plots import plot_run

        files, _, _ = plot_run(out)
        print("  plots:     " + "\n             ".join(str(f) for f in files))
    if result.outcome == "error":
        eprint(f"hil run: error: {result.stop_reason}")
        return 1
    if result.outcome == "safety_stop":
        return EXIT_SAFETY
    return result.exit_code

