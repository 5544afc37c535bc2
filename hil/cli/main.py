"""``hil``: run HIL sessions, check configs, list scenarios, plot recordings, run a servo.

Exit codes: 0 completed, 3 safety stop, 2 bad input (message on stderr, no traceback),
1 internal error, 130 interrupted.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

from hil.cli.common import EXIT_BAD_INPUT, EXIT_INTERNAL, BadInput, eprint

VERBS = ("run", "check", "scenarios", "plot", "servo", "hub")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb in VERBS:
        importlib.import_module(f"hil.cli.{verb}").register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except BadInput as exc:
        eprint(f"hil {args.verb}: error: {exc}")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        eprint(f"hil {args.verb}: interrupted")
        return 130
    except Exception:  # noqa: BLE001
        import traceback

        traceback.print_exc()
        eprint(f"hil {args.verb}: internal error (exit {EXIT_INTERNAL})")
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
