"""``hil export RUN_DIR --to mcap|parquet|csv``: a recording made before, in another format."""
from __future__ import annotations

from hil.cli.common import run_on_recordings


def register(sub) -> None:
    p = sub.add_parser("export", help="write a recording again as mcap, parquet or csv")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a recording directory")
    p.add_argument("--to", required=True, choices=("mcap", "parquet", "csv"),
                   help="the format to write")
    p.add_argument("--out", metavar="DIR", help="write there (default: beside the recording)")
    p.add_argument("--force", action="store_true", help="replace a file of that format there")
    p.set_defaults(func=run)


def run(args) -> int:
    from hil.outputs.export import ExportError, export
    from hil.recorder import RecordingError

    target = run_on_recordings(lambda: export(args.run_dir, args.to, args.out, args.force),
                               args.run_dir, (ExportError, RecordingError))
    print(f"exported: {target}")
    return 0
