"""``hil run`` / ``hil check`` of a bilateral scenario (one with ``drives``, ``operator`` or
``bilateral``): the two-axis session of :mod:`hil.bilateral_session`."""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import BadInput, session_exit
from hil.config import ConfigError
from hil.scenarios import resolve


def _load_if_bilateral(args):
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
        return load_bilateral(path, list(args.overrides) + extra)
    except ConfigError as exc:
        raise BadInput(str(exc)) from None


def maybe_check(args) -> int | None:
    loaded = _load_if_bilateral(args)
    if loaded is None:
        return None
    c = loaded.cfg
    print(f"ok: {c.name}: bilateral {c.bilateral.architecture}, compensation "
          f"{c.bilateral.compensation}, {loaded.master.drive.kind}/{loaded.slave.drive.kind} "
          f"drives, {c.duration_s:g} s at {c.sample_time_s * 1e3:g} ms ({c.cycles} cycles, "
          f"{c.clock})")
    return 0


def maybe_run(args) -> int | None:
    """Run a bilateral scenario and return the exit code; None when it is not one."""
    loaded = _load_if_bilateral(args)
    if loaded is None:
        return None
    from hil.bilateral_session import plot_bilateral, run_bilateral
    from hil.cli.run import default_out, prepare_out, start_live

    if getattr(args, "can_log", None):
        raise BadInput("--can-log needs a canopen drive")
    out = Path(args.out) if args.out else default_out(loaded.name)
    prepare_out(out, args.force)
    live = start_live(args, loaded.name)
    try:
        res = run_bilateral(loaded, out, handle_signals=True, live=live)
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
          f"force error rms {fmt('force_error_rms_N', ' N')} ({fmt('force_error_rel_peak')} of "
          f"peak); penetration {mm('max_penetration_m')}; transparency {fmt('transparency')}")
    arming = res.summary["arming"]
    if arming.get("exchange_median_s") is not None:
        print(f"  arming: {arming['cycles']} cycles, both exchanges median "
              f"{arming['exchange_median_s'] * 1e6:.0f} us, p99 "
              f"{arming['exchange_p99_s'] * 1e6:.0f} us")
    t = res.summary["timing"]
    if loaded.cfg.clock == "realtime" and "lateness_p99_s" in t:
        print(f"  lateness median {t['lateness_median_s'] * 1e6:.0f} us, p99 "
              f"{t['lateness_p99_s'] * 1e6:.0f} us, max {t['lateness_max_s'] * 1e6:.0f} us, "
              f"missed cycles {t['missed_cycles']}")
    from hil.recorder import SAMPLES_FILE

    print(f"  recording: {out / SAMPLES_FILE[loaded.cfg.recording.format]}")
    print(f"  summary:   {out / 'run.json'}")
    if loaded.cfg.recording.plots and not args.no_plots and res.rec.size:
        files = plot_bilateral(out)
        print("  plots:     " + "\n             ".join(str(f) for f in files))
    return session_exit("run", res.outcome, res.stop_reason, res.exit_code)
