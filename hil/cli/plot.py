"""``hil plot DIR``: (re)make the plots of a recording; says when it was truncated.

A recording that cannot be read at all (no samples file, garbage or binary data, a parquet
file without its footer) is bad input: a message naming the file, exit 2. Lines or run.json
keys that cannot be read are left out with a warning and the rest is plotted.
"""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import BadInput, eprint, run_on_recordings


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
    if _is_bilateral(d):
        return _plot_bilateral(d)
    warnings: list[str] = []
    files, truncated, rows = run_on_recordings(lambda: (plot_run(d, warnings), warnings),
                                               str(d), (RecordingError,))
    if truncated:
        print(f"warning: {d} is a truncated recording ({rows} rows): the run did not finish "
              f"writing it")
    for f in files:
        print(f)
    return 0


def _is_bilateral(d: Path) -> bool:
    """Whether ``d`` holds a bilateral recording (docs/bilateral.md): its run.json says
    ``kind: bilateral``, or the first line of samples.csv names more bilateral-only columns
    than single-axis-only ones (a damaged header still says which kind it was)."""
    import json

    from hil.bilateral import COLUMNS as BILATERAL
    from hil.recorder import ALL_COLUMNS as SINGLE
    from hil.recorder import RUN_JSON, SAMPLES

    try:
        meta = json.loads((d / RUN_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        meta = None
    if isinstance(meta, dict):
        if meta.get("kind") == "bilateral":
            return True
        if meta.get("columns") == list(SINGLE):  # a single-axis run.json lists its columns
            return False
    try:
        with open(d / SAMPLES, "rb") as fh:
            first = fh.readline(4096)
    except OSError:
        return False
    names = set(first.decode("ascii", "replace").rstrip("\r\n").split(","))
    only_bilateral, only_single = set(BILATERAL) - set(SINGLE), set(SINGLE) - set(BILATERAL)
    return len(names & only_bilateral) > len(names & only_single)


def _plot_bilateral(d: Path) -> int:
    from hil.bilateral_session import plot_bilateral
    from hil.recorder import RecordingError

    warnings: list[str] = []
    try:
        files = plot_bilateral(d, warnings)
    except RecordingError as exc:
        raise BadInput(f"{exc} [a bilateral recording: its header is in docs/recording.md]"
                       ) from None
    except OSError as exc:
        raise BadInput(f"{d}: {exc.strerror or exc}: {exc.filename or ''}") from None
    for w in warnings:
        eprint(f"warning: {w}")
    for f in files:
        print(f)
    return 0
