"""The drive abstraction every backend implements.

A session talks to a drive through :class:`Drive` only. The public methods own the state checks,
force clamping, timeouts and logging; a backend fills the small private hooks (``_open``,
``_enable``, ``_sample``, ``_command``, ``_disable``, ``_close``), as python-can's ``BusABC``
does with ``recv``/``_recv_internal``.

The cycle contract, the same for every backend: :meth:`Drive.sample` is the cycle boundary (on
CANopen, the SYNC). The drive applies the force latched by the previous :meth:`Drive.command`
over the period that just ended, then reports its state sampled at the boundary. The first
sample after :meth:`Drive.enable` reports the initial state without advancing.
"""
from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("drivers")


class DriveError(RuntimeError):
    """A drive problem that ends a session; ``reason`` is a short machine-readable tag."""

    reason = "drive_error"


class DriveTimeout(DriveError):
    """The drive did not answer in time (no feedback, SDO timeout, heartbeat lost)."""

    reason = "drive_timeout"


class DriveBusError(DriveError):
    """The transport to the drive failed (connection reset or closed, bus error)."""

    reason = "bus_error"


class DriveFault(DriveError):
    """The drive reported a fault (EMCY, fault bit in the statusword)."""

    reason = "drive_fault"

    def __init__(self, message: str, error_code: int = 0) -> None:
        super().__init__(message)
        self.error_code = error_code


def check_heartbeat_times(period_s: float, timeout_s: float, prefix: str = "") -> None:
    """A heartbeat consumer's timeout [s] must exceed the producer period [s] (0 = no heartbeat)."""
    if period_s > 0 and timeout_s <= period_s:
        raise ValueError(f"{prefix}heartbeat_timeout_s ({timeout_s} s) must exceed "
                         f"{prefix}heartbeat_period_s ({period_s} s)")


@dataclass(slots=True)
class Feedback:
    """One cycle's drive state, sampled at the cycle boundary.

    position_m: encoder position [m]; velocity_m_s: drive-reported velocity [m/s] (nan if the
    drive does not report it); force_actual_N: force the drive applied [N]; contact_force_N: the
    true external force [N] where an emulated plant knows it, else nan; fresh: False when this
    cycle's feedback did not arrive and the values are the previous ones.
    """

    position_m: float = 0.0
    velocity_m_s: float = math.nan
    force_actual_N: float = 0.0
    contact_force_N: float = math.nan
    statusword: int = 0
    error_code: int = 0
    fresh: bool = True


class Drive(ABC):
    """A servo drive in cyclic synchronous force (torque) mode.

    Lifecycle: ``open()`` (connect, configure) -> ``enable()`` (to Operation Enabled) ->
    cycles of ``sample()``/``command(force)`` -> ``disable()`` -> ``close()``. ``disable`` and
    ``close`` are safe to call in any state and more than once; a context manager calls both.
    """

    #: registry name of the backend
    kind = "abstract"
    #: longest wait for one cycle's feedback [s] (0: the backend never waits)
    feedback_timeout_s: float = 0.0

    def __init__(self, sample_time_s: float, force_limit_N: float) -> None:
        if not sample_time_s > 0:
            raise ValueError(f"sample_time_s must be > 0, got {sample_time_s}")
        self.sample_time_s = sample_time_s
        self.force_limit_N = force_limit_N
        self.is_open = False
        self.enabled = False
        self.cycles = 0
        self.last_feedback = Feedback()
        self._armed = False  # enable() was attempted and no disable() has completed since
        self._disable_warned = False  # a failed disable was warned about since the enable
        #: emulators started before open() and closed after close() (the in-process servo)
        self.companions: list = []

    # -- what the session needs of every backend -----------------------------------------
    @classmethod
    def from_config(cls, cfg, **kwargs: Any) -> Drive:
        """The backend built from a run configuration (``hil.config.RunConfig``)."""
        raise NotImplementedError(f"{cls.__name__} has no from_config")

    @property
    def where(self) -> str:
        """The drive and its link, for messages."""
        return f"{self.kind} drive"

    def link_stats(self) -> dict:
        """The backend's own counters (CAN late TPDOs, serial CRC errors, ...), for run.json."""
        stats = getattr(self, "stats", None)
        return dict(stats) if isinstance(stats, dict) else {}

    # -- public API ---------------------------------------------------------------------
    def open(self) -> None:
        if self.is_open:
            return
        for c in self.companions:
            c.start()
        try:
            self._open()
        except BaseException:
            self._close_companions()
            raise
        self.is_open = True
        log.debug("%s drive opened", self.kind)

    def enable(self) -> None:
        if not self.is_open:
            self.open()
        self._armed = True
        self._disable_warned = False
        self._enable()
        self.enabled = True
        self.cycles = 0
        log.info("%s drive enabled (Operation Enabled)", self.kind)

    def sample(self) -> Feedback:
        """Cycle boundary: advance the drive one period and return its sampled state."""
        if not self.enabled:
            raise DriveError("sample() on a drive that is not enabled")
        fb = self._sample()
        self.last_feedback = fb
        self.cycles += 1
        return fb

    def command(self, force_N: float) -> float:
        """Latch the force [N] for the next period; returns the force after clamping."""
        if not self.enabled:
            raise DriveError("command() on a drive that is not enabled")
        if not math.isfinite(force_N):
            force_N = 0.0
        lim = self.force_limit_N
        f = lim if force_N > lim else (-lim if force_N < -lim else force_N)
        self._command(f)
        return f

    def skip(self, cycles: int) -> None:
        """Real-time overrun: ``cycles`` cycle boundaries passed without a sample.

        A real drive keeps applying its last force meanwhile, by itself (the default hook does
        nothing). The emulated plants do the same: the direct backend steps its plant over the
        gap, and the CANopen backend's SYNC counter tells the virtual servo how many periods
        passed.
        """
        if cycles > 0 and self.enabled:
            self._skip(cycles)

    def disable(self) -> None:
        """Force to zero and leave Operation Enabled; never raises for a drive already gone."""
        if not self.is_open or not self._armed:
            return
        was = self.enabled
        self.enabled = False
        try:
            self._disable()
            self._armed = False
        except Exception as exc:  # noqa: BLE001 (the session is ending; report and carry on)
            # said once per enable: close() tries again, and fails the same way, quietly
            log.log(logging.DEBUG if getattr(self, "_disable_warned", False) else logging.WARNING,
                    "%s drive: disable failed: %s", self.kind, exc)
            self._disable_warned = True
        if was:
            log.info("%s drive disabled", self.kind)

    def close(self) -> None:
        if not self.is_open:
            return
        self.disable()
        try:
            self._close()
        except Exception as exc:  # noqa: BLE001 (a dead bus: the session is ending; report, carry on)
            log.warning("%s drive: close failed: %s", self.kind, exc)
        finally:
            self.is_open = False
            self._close_companions()

    def _close_companions(self) -> None:
        for c in reversed(self.companions):
            try:
                c.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("closing %r failed: %s", c, exc)

    def fault_reset(self) -> None:
        """Clear a drive fault (CiA 402 controlword bit 7)."""
        self._fault_reset()

    def truth(self) -> dict:
        """Emulator-only ground truth (true position, contact force); empty for real drives."""
        return {}

    def __enter__(self) -> Drive:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- backend hooks ------------------------------------------------------------------
    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _enable(self) -> None: ...

    @abstractmethod
    def _sample(self) -> Feedback: ...

    @abstractmethod
    def _command(self, force_N: float) -> None: ...

    @abstractmethod
    def _disable(self) -> None: ...

    def _close(self) -> None:
        pass

    def _skip(self, cycles: int) -> None:
        pass

    def _fault_reset(self) -> None:
        pass
