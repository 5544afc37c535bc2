"""``hil plot DIR``: (re)make the plots of a recording; says when it was truncated.

A recording that cannot be read at all (no samples file, garbage or binary data, a parquet
file without its footer) is bad input: a message naming the file, exit 2. Lines or run.json
keys that cannot be read are left out with a warning and the rest is plotted.
"""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import BadInput, eprint


def register(sub) -> None:
    p = sub.add_parser("plot", help="plot a recording directory")
    p.add_argument("run_dir", metavar="DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.plots import plot_run
    from hil.recorder import PARQUET, SAMPLES, RecordingError

    d = Path(args.run_dir)
    if not d.is_dir():
        raise BadInput(f"{d}: not a directory")
    if not ((d / SAMPLES).is_file() or (d / PARQUET).is_file()):
        raise BadInput(f"{d}: no {SAMPLES} or {PARQUET} (not a recording directory)")
    if _is_bilateral(d / SAMPLES):
        return _plot_bilateral(d)
    warnings: list[str] = []
    try:
        files, truncated, rows = plot_run(d, warnings)
    except RecordingError as exc:
        raise BadInput(str(exc)) from None
    except OSError as exc:
        raise BadInput(f"{d}: {exc.strerror or exc}: {exc.filename or ''}") from None
    for w in warnings:
        eprint(f"warning: {w}")
    if truncated:
        print(f"warning: {d} is a truncated recording ({rows} rows): the run did not finish "
              f"writing it")
    for f in files:
        print(f)
    return 0


def _is_bilateral(samples: Path) -> bool:
    """Whether ``samples`` starts with the bilateral header (docs/bilateral.md)."""
    from hil.bilateral import COLUMNS

    try:
        with open(samples, "rb") as fh:
            first = fh.readline(4096)
    except OSError:
        return False
    return first.rstrip(b"\r\n") == ",".join(COLUMNS).encode()


def _plot_bilateral(d: Path) -> int:
    from hil.bilateral_session import plot_bilateral
    from hil.recorder import RecordingError

    warnings: list[str] = []
    try:
        files = plot_bilateral(d, warnings)
    except RecordingError as exc:
        raise BadInput(str(exc)) from None
    for w in warnings:
        eprint(f"warning: {w}")
    for f in files:
        print(f)
    return 0
