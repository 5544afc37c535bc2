"""The progress and real-time status line (issue 21: ~93 characters wrapped on an 80-column
terminal): tqdm's bar sized to the terminal, the status trimmed to fit."""
import io
import re

import numpy as np
import pytest

from hil.clock import RealtimeClock
from hil.session import _Progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


class _Core:
    def __init__(self) -> None:
        self.rec = np.zeros((8, 20))
        self.rec[:, 1] = 0.0101
        self.rec[:, 3] = 0.0123
        self.rec[:, 12] = 0.2345


def _render(ncols: int, clock) -> list[str]:
    stream = _Tty()
    bar = _Progress(20000, 0.001, enabled=True, status=True, ncols=ncols, stream=stream)
    for k in (1000, 5000, 19999):
        bar.t0 = bar.last = -100.0  # past the 1 s before the first line and the 0.2 s between
        bar.update(k, _Core(), None, clock)
    bar.close()
    text = re.sub(r"\x1b\[[0-9;]*[A-Za-z]", "", stream.getvalue())  # cursor controls
    return [seg for seg in re.split(r"[\r\n]", text) if seg.strip()]


@pytest.mark.parametrize("ncols", [80, 60, 40])
def test_realtime_status_fits_the_terminal(ncols):
    lines = _render(ncols, RealtimeClock(0.001, 0.0))
    assert lines, "nothing shown"
    assert max(len(s) for s in lines) <= ncols, lines
    assert sum("s err" in s for s in lines) >= 3, lines


def test_the_whole_status_fits_80_columns():
    lines = _render(80, RealtimeClock(0.001, 0.0))
    assert "late p99" in lines[-1] and "missed 0" in lines[-1], lines[-1]
    assert "+2.200mm" in lines[-1] and "rtt 234.5ms" in lines[-1]


def test_not_a_terminal_gets_plain_lines():
    stream = io.StringIO()
    bar = _Progress(20000, 0.001, enabled=True, status=True, stream=stream)
    bar.t0 = bar.last = bar.last_line = -100.0
    bar.update(5000, _Core(), None, None)
    bar.close()
    out = stream.getvalue()
    assert out.count("\n") == 1 and "\r" not in out and "err +2.200mm" in out
