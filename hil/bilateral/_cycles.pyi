"""Type stub for the compiled bilateral cycles (hil/bilateral/_cycles.pyx)."""
from collections.abc import Callable
from typing import Any

from typing_extensions import disjoint_base

ARCH_CODES: dict[str, int]
COMP_CODES: dict[str, int]
DELAY_SOURCES: dict[str, int]

def run_cycles(loop: Any, should_stop: Callable[[], bool]) -> tuple[str, str, int]:
    """Run a :class:`hil.bilateral.BilateralLoop` to its end or a stop: (outcome,
    stop_reason, rows), the rows written into ``loop.rec``."""

def highpass2_response(x: Any, a: float) -> Any:
    """The cdob_tv kernel's (1 - P)^2 over ``x`` (tests)."""

@disjoint_base
class SplitStages:
    """One node's half of the bilateral cycle over a real link (side master or slave)."""

    @property
    def side(self) -> str: ...
    @property
    def fwd(self) -> Any: ...
    @property
    def bwd(self) -> Any: ...
    def __init__(self, loop: Any, side: str) -> None: ...
    def slave_cycle(self, k: int, x_s: float, pkt: Any) -> float: ...
    def slave_values(self) -> tuple[float, float, float, float]: ...
    def master_receive(self, k: int, x_m: float, pkt: Any) -> tuple[float, float]: ...
    def master_control(self, raw: float, f_env: float) -> tuple[float, bool]: ...
    @property
    def forces_finite(self) -> bool: ...
    def write_back(self, loop: Any) -> None: ...
