"""Running an emulated drive as a stand-alone process until it is told to stop."""
from __future__ import annotations

import contextlib
import signal
import threading


@contextlib.contextmanager
def stop_on_signals(stop_event: threading.Event | None = None):
    """Yield the event that ends the run: ``stop_event`` if given, else a new one that SIGINT and
    SIGTERM set (in the main thread); the previous handlers are restored on exit."""
    if stop_event is not None:
        yield stop_event
        return
    stop = threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
