"""``hil report RUN_DIR|SWEEP_DIR``: one self-contained interactive HTML file (Bokeh)."""
from __future__ import annotations

from hil.cli.common import run_on_recordings


def register(sub) -> None:
    p = sub.add_parser("report", help="write an interactive HTML report of a run or a sweep")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a recording or a sweep directory")
    p.add_argument("--out", metavar="FILE", help="the HTML file (default RUN_DIR/report.html)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.outputs.report import ReportError, write_report
    from hil.recorder import RecordingError

    path = run_on_recordings(lambda: (write_report(args.run_dir, args.out), []), args.run_dir,
                             (ReportError, RecordingError))
    print(f"report: {path}")
    return 0
