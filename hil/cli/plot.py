"""``hil plot DIR``: (re)make the plots of a recording; says when it was truncated."""
from __future__ import annotations

from pathlib import Path

from hil.cli.common import BadInput


def register(sub) -> None:
    p = sub.add_parser("plot", help="plot a recording directory")
    p.add_argument("run_dir", metavar="DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.plots import plot_run

    d = Path(args.run_dir)
    if not (d / "samples.csv").is_file():
        raise BadInput(f"{d}: no samples.csv (not a recording directory)")
    files, truncated, rows = plot_run(d)
    if truncated:
        print(f"warning: {d} is a truncated recording ({rows} rows): the run did not finish "
              f"writing it")
    for f in files:
        print(f)
    return 0
