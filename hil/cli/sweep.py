"""``hil sweep SPEC.yaml``: run a parameter sweep (docs/sweeps.md)."""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import BadInput, eprint

SWEEPS_DIR = Path("runs") / "sweeps"
#: --workers above this many per core is refused (the points are CPU-bound)
MAX_WORKERS_PER_CORE = 4


def register(sub) -> None:
    p = sub.add_parser("sweep", help="run a parameter sweep (a spec YAML) into a results table")
    p.add_argument("spec", metavar="SPEC.yaml", help="sweep spec (base scenario, axes, plots)")
    p.add_argument("--out", metavar="DIR",
                   help="results directory (default runs/sweeps/NAME); a sweep already there "
                        "is resumed: its finished points are skipped")
    p.add_argument("--workers", type=int, metavar="N",
                   help="local worker processes (default: the cores available, at most 4 "
                        "per core; 0: run the points in this process, one after another)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this dask.distributed scheduler instead of a local pool")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key for every point (after the spec's set:)")
    p.add_argument("--record", action="store_true",
                   help="keep every point's recording under DIR/points/POINT_ID/")
    p.add_argument("--fresh", action="store_true",
                   help="discard the results already in DIR and run every point")
    p.add_argument("--no-plots", action="store_true", help="skip the plots and summary.md")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.config import ConfigError
    from hil.sweep.engines import default_workers, make_engine
    from hil.sweep.runner import run_sweep
    from hil.sweep.spec import load_spec
    from hil.sweep.table import TableMismatch

    if args.workers is not None and args.workers < 0:
        raise BadInput(f"--workers must be >= 0, got {args.workers}")
    cores = default_workers()
    if args.workers is not None and args.workers > MAX_WORKERS_PER_CORE * cores:
        raise BadInput(f"--workers {args.workers}: at most {MAX_WORKERS_PER_CORE} per core, "
                       f"{MAX_WORKERS_PER_CORE * cores} on the {cores} cores this process may use")
    if args.scheduler and args.workers is not None:
        raise BadInput("--workers is for the local pool; a --scheduler brings its own workers")
    if args.scheduler and not args.scheduler.startswith(("tcp://", "tls://", "inproc://")):
        raise BadInput(f"--scheduler {args.scheduler}: expected tcp://HOST:PORT")
    if not Path(args.spec).is_file():
        raise BadInput(f"{args.spec}: file not found")
    try:
        spec = load_spec(args.spec)
    except ConfigError as exc:
        raise BadInput(str(exc)) from None
    out = Path(args.out) if args.out else SWEEPS_DIR / spec.name
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a directory")
    try:
        engine = make_engine(args.workers, args.scheduler)
    except (OSError, TimeoutError, RuntimeError, ValueError) as exc:
        raise BadInput(f"--scheduler {args.scheduler}: cannot use it: {exc}") from None
    try:
        result = run_sweep(spec, out, engine, extra=tuple(args.overrides), record=args.record,
                           fresh=args.fresh, progress=not args.quiet, plots=not args.no_plots)
    except ConfigError as exc:
        raise BadInput(str(exc)) from None
    except TableMismatch as exc:
        raise BadInput(f"{exc}; use another --out, or --fresh to start it anew") from None
    except OSError as exc:
        raise BadInput(f"--out {out}: {exc.strerror or exc}") from None
    finally:
        engine.close()
    stopped = result.outcomes.get("safety_stop", 0)
    print(f"{spec.name}: {result.total} points, {result.ran} run, {result.skipped} done before, "
          f"{stopped} safety stops, {result.errors} errors; {result.wall_s:.1f} s")
    print(f"  table:  {out / 'results.parquet'} (and results.csv)")
    for f in result.plots:
        print(f"  {'plot:  ' if f.suffix == '.png' else 'summary:'} {f}")
    if result.errors:
        eprint(f"hil sweep: {result.errors} points ended in an error (column 'error')")
    return 0
