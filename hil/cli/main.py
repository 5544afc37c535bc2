"""``hil``: run HIL sessions, check configs, list scenarios, plot recordings, run a servo.

Exit codes: 0 completed, 3 safety stop, 2 bad input (message on stderr, no traceback),
1 internal error, 130 interrupted (SIGINT or SIGTERM, at any moment).
"""
from __future__ import annotations

import signal
import sys

VERBS = ("run", "check", "scenarios", "plot", "export", "report", "servo", "hub", "sweep", "probe",
         "identify")
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def _terminate_as_interrupt(signum, _frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def build_parser():
    import argparse
    import importlib

    p = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb in VERBS:
        importlib.import_module(f"hil.cli.{verb}").register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    # SIGTERM ends the process as Ctrl-C does (exit 130, drive disabled, recording closed),
    # from the first line on; the heavy imports come after, so an early signal is clean too
    signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    verb = "?"
    try:
        args = build_parser().parse_args(argv)
        verb = args.verb
        import logging

        logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                            format="%(levelname)s %(name)s: %(message)s")
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        _eprint(f"hil {verb}: interrupted")
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001
        from hil.cli.common import BadInput

        if isinstance(exc, BadInput):
            _eprint(f"hil {verb}: error: {exc}")
            return EXIT_BAD_INPUT
        import traceback

        traceback.print_exc()
        _eprint(f"hil {verb}: internal error (exit {EXIT_INTERNAL})")
        return EXIT_INTERNAL


def _eprint(text: str) -> None:
    print(text, file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
