# PYTHON_ARGCOMPLETE_OK
"""``hil``: run HIL sessions, check configs, list scenarios, plot, run a servo or robot node.

Exit codes: 0 completed, 3 safety stop, 2 bad input (message on stderr, no traceback),
1 internal error, 130 interrupted (SIGINT or SIGTERM, at any moment). A reader of stdout or
stderr that goes away (``hil run ... | head``) changes none of them: what was left to print is
dropped, the session and its plots finish as they would have.

``-v``/``-vv`` (more log output) and ``-q`` (errors only, no progress line) go before or after
the verb. Shell completion (argcomplete): ``eval "$(register-python-argcomplete hil)"``.
"""
from __future__ import annotations

import os
import signal
import sys

VERBS = ("run", "check", "scenarios", "plot", "export", "report", "servo", "hub", "sweep", "probe",
         "identify", "robot", "join")
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def _terminate_as_interrupt(signum, _frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def version() -> str:
    """The installed distribution's version ("unknown" when it is not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("smith-hil")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser():
    import argparse
    import importlib

    p = argparse.ArgumentParser(prog="hil", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="more log output (-vv: debug); also after the verb")
    p.add_argument("-q", "--quiet", dest="quiet_top", action="store_true",
                   help="errors only, no progress line; also after the verb")
    sub = p.add_subparsers(dest="verb", metavar="VERB", required=True)
    for verb in VERBS:
        importlib.import_module(f"hil.cli.{verb}").register(sub)
    for sp in sub.choices.values():
        _add_verbosity(sp)
    return p


def _add_verbosity(sp) -> None:
    """``-v`` and ``-q`` after the verb too (a verb's own ``--quiet`` gets ``-q`` beside it)."""
    import argparse

    sp.add_argument("-v", "--verbose", dest="verbose_verb", action="count", default=0,
                    help="more log output (-vv: debug)")
    try:
        sp.add_argument("-q", "--quiet", dest="quiet", action="store_true",
                        help="errors only, no progress line")
    except argparse.ArgumentError:  # the verb has its own --quiet: -q is the same switch
        try:
            sp.add_argument("-q", dest="quiet", action="store_true", help=argparse.SUPPRESS)
        except argparse.ArgumentError:  # and its own -q
            pass


def _log_level(args) -> int:
    import logging

    if args.quiet:
        return logging.ERROR
    return logging.WARNING - 10 * min(args.verbose + args.verbose_verb, 2)


def _complete(parser) -> None:
    """Shell completion, when argcomplete is installed and the shell asks (else nothing)."""
    if "_ARGCOMPLETE" not in os.environ:
        return
    try:
        import argcomplete
    except ImportError:
        return
    argcomplete.autocomplete(parser)


class _PipeSafe:
    """A text stream whose reader may go away: on the first ``BrokenPipeError`` its file
    descriptor is pointed at /dev/null (so the interpreter's own flush at exit is quiet too)
    and the rest of the output is dropped."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def _drop(self) -> None:
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self._stream.fileno())
            os.close(null)
        except (OSError, ValueError):
            pass

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._drop()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._drop()

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _guard_pipes() -> None:
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if stream is not None and not isinstance(stream, _PipeSafe):
            try:
                stream.fileno()
            except (OSError, ValueError, AttributeError):
                continue  # not a real file (pytest's capture): nothing to guard
            setattr(sys, name, _PipeSafe(stream))


def main(argv: list[str] | None = None) -> int:
    _guard_pipes()
    # SIGTERM ends the process as Ctrl-C does (exit 130, drive disabled, recording closed),
    # from the first line on; the heavy imports come after, so an early signal is clean too
    signal.signal(signal.SIGTERM, _terminate_as_interrupt)
    verb = "?"
    try:
        parser = build_parser()
        _complete(parser)
        args = parser.parse_args(argv)
        verb = args.verb
        args.quiet = bool(getattr(args, "quiet", False) or args.quiet_top)
        import logging

        logging.basicConfig(level=_log_level(args), format="%(levelname)s %(name)s: %(message)s")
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


def console() -> None:
    """The ``hil`` command (and ``python -m hil``): :func:`main`, then the process ends with
    its exit code.

    A process that read or wrote a recording holds Apache Arrow's thread pools, which Arrow
    tears down in a C++ static destructor that races its own workers: on a busy host about one
    exit in a hundred aborts after the work is done ("terminate called without an active
    exception", SIGABRT; apache/arrow#34314 and #39862). Once pyarrow is loaded, the exit
    therefore does what the interpreter's own exit does (non-daemon threads joined, atexit
    handlers run, every file still open flushed, stdout and stderr too) and ends with
    ``os._exit``, which skips those destructors.
    """
    rc = main()
    if "pyarrow" not in sys.modules:
        sys.exit(rc)
    exit_without_static_destructors(rc)


def exit_without_static_destructors(rc: int) -> None:
    """End the process as the interpreter would, less C++ static destructors (see
    :func:`console`)."""
    import atexit
    import gc
    import io
    import threading

    shutdown = getattr(threading, "_shutdown", None)  # joins non-daemon threads, runs
    if shutdown is not None:                         # threading's own atexit list
        shutdown()
    else:  # pragma: no cover - every CPython this supports has it
        for t in threading.enumerate():
            if t is not threading.main_thread() and not t.daemon:
                t.join()
    atexit._run_exitfuncs()
    writers = (io.TextIOWrapper, io.BufferedWriter, io.BufferedRandom)
    try:
        gc.collect()  # what only a cycle held is finalized (and a file there closed)
        # type(), not isinstance(): a proxy may raise on any attribute, __class__ too
        # (canopen's Network placeholder does)
        still_open = [o for o in gc.get_objects() if issubclass(type(o), writers)]
    except Exception:  # noqa: BLE001 - a finalizer that raises: the exit goes on
        still_open = []
    for stream in [*still_open, sys.stdout, sys.stderr]:
        try:
            if stream is not None and not stream.closed:
                stream.flush()
        except Exception:  # noqa: BLE001 - a stream that cannot flush: the others still do
            pass
    os._exit(rc)


def _eprint(text: str) -> None:
    print(text, file=sys.stderr)


if __name__ == "__main__":
    console()
