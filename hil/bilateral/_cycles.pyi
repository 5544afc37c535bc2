"""Type stub for the compiled bilateral cycles (hil/bilateral/_cycles.pyx)."""
from collections.abc import Callable
from typing import Any

ARCH_CODES: dict[str, int]
COMP_CODES: dict[str, int]
DELAY_SOURCES: dict[str, int]

def run_cycles(loop: Any, should_stop: Callable[[], bool]) -> tuple[str, str, int]:
    """Run a :class:`hil.bilateral.BilateralLoop` to its end or a stop: (outcome,
    stop_reason, rows), the rows written into ``loop.rec``."""

def highpass2_response(x: Any, a: float) -> Any:
    """The cdob_tv kernel's (1 - P)^2 over ``x`` (tests)."""
