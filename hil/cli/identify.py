"""``hil identify DRIVE.yaml``: identify the moving mass, magnet bias and friction of an axis.

A guarded run on the drive of DRIVE.yaml (any backend): sweeps at constant velocity both ways,
then a band-limited force excitation (:mod:`hil.identify`). Writes ``identify.yaml`` (a
``robot:`` section, and ``plant:`` for the virtual servo), ``identify.json`` and one plot per
fit into ``--out``. Exit codes: 0 identified, 3 safety stop (the reason printed; the drive is
disabled), 2 bad input, 130 interrupted.
"""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import EXIT_OK, EXIT_SAFETY, BadInput, add_config_args, load, refuse_bilateral


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(","))
    except ValueError:
        raise BadInput(f"--speeds: not a comma-separated list of numbers: {text[:80]!r}") \
            from None
    if not values or not all(v > 0 for v in values):
        raise BadInput(f"--speeds: speeds must be > 0 m/s: {text[:80]!r}")
    return values


def prepare_out(out: Path, force: bool) -> None:
    """Refuse an ``out`` that holds an identification unless ``force`` (then its files are
    removed, nothing else), before the drive is opened."""
    from hil.identify import OUTPUT_FILES

    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a directory")
    old = [f for f in OUTPUT_FILES if (out / f).exists()]
    if old and not force:
        raise BadInput(f"--out {out}: already holds an identification ({', '.join(old)}); "
                       f"choose another directory or add --force to replace it")
    for f in old:
        try:
            (out / f).unlink()
        except OSError as exc:
            raise BadInput(f"--out {out}: cannot replace {f}: {exc.strerror or exc}") from None


def register(sub) -> None:
    p = sub.add_parser("identify", help="identify mass, bias force and friction of the axis "
                                        "(guarded run; writes robot:/plant: YAML and plots)")
    add_config_args(p, "DRIVE.yaml")
    p.add_argument("--out", default="runs/identify", help="output directory (default "
                                                           "runs/identify)")
    p.add_argument("--force", action="store_true",
                   help="replace the identification already in --out (never done without it)")
    p.add_argument("--force-limit", type=float, default=10.0, metavar="N",
                   help="force clamp of the run [N] (default 10; at most safety.force_limit_N)")
    p.add_argument("--speeds", default="0.02,0.05,0.1,0.15,0.2", metavar="V,V,...",
                   help="sweep speeds [m/s], each at most 10 (the whole run at most 600 s)")
    p.add_argument("--stroke", type=float, default=0.06, metavar="M",
                   help="sweep length [m], centred on --center (default 0.06; at least 0.004)")
    p.add_argument("--center", type=float, default=0.0, metavar="M", help="[m] (default 0)")
    p.add_argument("--excitation", type=float, default=2.0, metavar="N",
                   help="peak of the multisine force [N] (default 2; at most safety.force_limit_N)")
    p.add_argument("--excitation-time", type=float, default=4.0, metavar="S",
                   help="length of the excitation [s] (default 4; at least 1)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.identify import IdentifyOptions, check_options, run_identification, write_outputs
    from hil.session import open_drive

    refuse_bilateral(args.config, "identify")
    cfg = load(args)
    for name in ("force_limit", "stroke", "excitation", "excitation_time"):
        if not getattr(args, name) > 0:
            raise BadInput(f"--{name.replace('_', '-')}: must be > 0")
    opts = IdentifyOptions(force_limit_N=args.force_limit, speeds_m_s=_floats(args.speeds),
                           stroke_m=args.stroke, center_m=args.center,
                           excitation_N=args.excitation, excitation_s=args.excitation_time,
                           seed=cfg.seed)
    try:
        check_options(opts, cfg.sample_time_s, cfg.safety.force_limit_N)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    out = Path(args.out)
    prepare_out(out, args.force)
    wait = None
    if cfg.clock == "realtime":
        from hil.clock import RealtimeClock

        clock = RealtimeClock(cfg.sample_time_s, cfg.realtime.spin_margin_s)

        def wait() -> None:
            if not clock.started:
                clock.start()
            clock.wait()

    try:
        res = run_identification(
            open_drive(cfg), sample_time_s=cfg.sample_time_s, mass_guess_kg=cfg.robot.mass_kg,
            min_position_m=cfg.safety.min_position_m, max_position_m=cfg.safety.max_position_m,
            watchdog_cycles=cfg.safety.watchdog_cycles, opts=opts, wait=wait, out_dir=out)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if res.outcome != "completed":
        print(f"identify: safety stop after {res.cycles} cycles: {res.reason} (drive disabled)")
        return EXIT_SAFETY
    virtual = cfg.drive.kind == "direct" or cfg.drive.virtual_servo == "inprocess"
    path = write_outputs(res, out, virtual=virtual)
    print(path.read_text(), end="")
    if virtual:
        p = cfg.plant
        truth = {"mass_kg": p.mass_kg, "bias_force_N": p.bias_force_N,
                 "bias_ripple_N": p.bias_ripple_N, "bias_ripple_period_m": p.bias_ripple_period_m,
                 "viscous_Ns_per_m": p.viscous_Ns_per_m, "coulomb_N": p.coulomb_N}
        print("# against the configured plant: " + ", ".join(
            f"{k} {res.params[k].value:.4g} vs {v:g}" for k, v in truth.items()))
    print(f"identify: {res.cycles} cycles; wrote {path}, {out / 'identify.json'}, "
          + ", ".join(str(f) for f in res.plots))
    return EXIT_OK
