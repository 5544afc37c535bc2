"""Several CiA 402 nodes on one CAN bus: one python-can bus, one canopen Network, one SYNC.

A :class:`SharedCanopenBus` is what two (or more) :class:`drivers.canopen_drive.CanopenDrive`
axes attach to when their drive files name the same ``drive.bus`` (a bilateral session's master
and slave on one socketcan interface, one socketcand connection, one ``hilsync`` channel). A
real CAN interface is one reader: frames are demultiplexed by COB-ID here, never lost to the
other drive's ``recv``.

* **Set-up (SDO phase).** One :class:`canopen.Network` holds every attached drive's
  :class:`canopen.RemoteNode`; one :class:`can.Notifier` (started while any drive talks SDO,
  stopped when the cyclic phase begins) feeds it, so each node's SDO client gets its own
  answers (0x580+id) and NMT commands name their node.
* **Cycle.** The exchange happens once per cycle, in the first ``sample()`` of the cycle (the
  *trigger*): frames that came between cycles are routed by COB-ID (late TPDOs, heartbeats,
  EMCY); the RPDOs every cyclic drive holds (on a batching bus) and one SYNC leave in that order
  (one write on socketcand); then the TPDOs of all cyclic nodes are collected, each to its
  drive, until every node's set is in or the longest ``feedback_timeout_s`` of the cyclic
  drives has passed. The other drives' ``sample()`` in the same cycle takes its result without
  another SYNC. A drive whose own result is still pending starts no exchange; one that already
  took its result starts the next. So ``master.sample(); slave.sample()`` is one SYNC, both
  nodes' TPDOs, and the RPDOs of both ``command()`` calls go before the next SYNC.
* **Errors.** What a frame says about one node (an EMCY in the cyclic phase, a heartbeat that
  is not OPERATIONAL) is raised by *that* drive's ``sample()``, not by the trigger's; a
  transport error is raised by the drive that was using the bus, and marks every attached drive
  dead (the bus is gone for all of them).
* **SYNC counter.** One counter for the bus (1..240 when any attached drive has
  ``drive.sync_counter``); a skip (real-time overrun) advances it once per gap, whichever drive
  reports it first.

Times in seconds.
"""
from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Any

import can
import canopen

from drivers.protocol import cia301 as L
from drivers.protocol.can_bus import (
    TRANSPORT_ERRORS,
    bus_description,
    describe_error,
    open_bus,
    recv_before,
    send_batch,
)
from drivers.protocol.drive import DriveBusError, DriveError

if TYPE_CHECKING:
    from drivers.canopen_drive import CanopenDrive

log = logging.getLogger("drivers.canopen")


class SharedCanopenBus:
    """One CAN bus shared by several :class:`CanopenDrive` nodes (see the module docstring).

    bus_cfg: the drive files' ``bus`` section (opened at the first drive's ``open()``, shut
    down after the last one's ``close()``); bus: an open python-can bus to use instead (never
    shut down here). Drives attach with ``CanopenDrive(..., network=this)``; each node id
    at most once.
    """

    def __init__(self, bus_cfg: Any = None, *, bus: can.BusABC | None = None) -> None:
        if bus_cfg is None and bus is None:
            raise ValueError("SharedCanopenBus needs bus_cfg or bus")
        self.bus_cfg = bus_cfg
        self._given_bus = bus
        self.bus: can.BusABC | None = None
        self.network: canopen.Network | None = None
        self.notifier: can.Notifier | None = None
        self.rx_errors: Any = None  # the notifier's error listener (canopen_drive's)
        #: every drive attached (in attach order), and those open now
        self.drives: list[CanopenDrive] = []
        self._open: list[CanopenDrive] = []
        self._by_node: dict[int, CanopenDrive] = {}
        self._results: dict[CanopenDrive, Any] = {}
        self._errors: dict[CanopenDrive, DriveError] = {}
        self._sync_count = 0
        self._skipped = False
        self._owners_parts: list = []
        self._owners_map: dict = {}
        self._logging = False  # any open drive writes a CAN log
        #: counters: SYNCs sent, frames routed to no attached node
        self.stats = {"syncs": 0, "unrouted": 0}

    @property
    def where(self) -> str:
        """``interface:channel`` of the shared bus, for messages."""
        if self._given_bus is not None:
            return str(self._given_bus.channel_info)
        return bus_description(self.bus_cfg)

    @property
    def sync_counter(self) -> bool:
        """SYNC carries the CiA 301 counter (any attached drive asks for it)."""
        return any(d.sync_counter for d in self.drives)

    # -- attachment ---------------------------------------------------------------------------
    def attach(self, drive: CanopenDrive) -> None:
        """Register ``drive`` (at its construction); ValueError when its node id is taken."""
        other = self._by_node.get(drive.node_id)
        if other is not None and other is not drive:
            raise ValueError(f"node id {drive.node_id} twice on {self.where}: each drive on one "
                             "bus needs its own drive.node_id")
        if drive not in self.drives:
            self.drives.append(drive)
            self._by_node[drive.node_id] = drive

    def acquire(self, drive: CanopenDrive, network_factory) -> tuple[can.BusABC, Any]:
        """The bus and the Network for ``drive.open()`` (the first one opens them;
        ``network_factory(bus)`` makes the Network)."""
        if self.bus is None:
            self.bus = self._given_bus if self._given_bus is not None else open_bus(self.bus_cfg)
            try:
                self.network = network_factory(self.bus)
            except BaseException:
                self._shutdown_bus()
                raise
            self._sync_count = 0
        if drive not in self._open:
            self._open.append(drive)
        self._logging = any(d._logger is not None for d in self._open)
        return self.bus, self.network

    def release(self, drive: CanopenDrive) -> None:
        """``drive`` closes: its node leaves the Network; the last one stops the notifier and
        shuts the bus down (unless it was given)."""
        self._results.pop(drive, None)
        self._errors.pop(drive, None)
        if self.network is not None:
            self.network.nodes.pop(drive.node_id, None)
        if drive in self._open:
            self._open.remove(drive)
        self._owners_parts = []
        self._logging = any(d._logger is not None for d in self._open)
        if self._open:
            return
        self._stop_notifier()
        if self.network is not None:
            self.network.bus = None
            self.network = None
        self._shutdown_bus()

    def _shutdown_bus(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None and self._given_bus is None:
            try:
                bus.shutdown()
            except Exception as exc:  # noqa: BLE001 - a dead bus; the session is ending
                log.warning("%s: bus shutdown failed: %s", self.where, exc)

    # -- phases -------------------------------------------------------------------------------
    def ensure_sdo(self, error_listener_factory) -> Any:
        """The notifier running (canopen's listeners, the drives' frame logs, the error
        listener ``error_listener_factory()``); returns the error listener."""
        self._owners_parts = []  # the SDO phase may remap the PDOs
        if self.notifier is None:
            assert self.network is not None and self.bus is not None
            listeners: list = list(self.network.listeners)
            if any(d._logger is not None for d in self._open):
                listeners.append(self._log_received)
            self.rx_errors = error_listener_factory()
            listeners.append(self.rx_errors)
            self.notifier = can.Notifier(self.bus, listeners, timeout=0.02)
            self.network.notifier = self.notifier
        return self.rx_errors

    def ensure_cyclic(self) -> None:
        """The notifier stopped: the cyclic exchange reads the bus itself."""
        if self.notifier is not None:
            self._stop_notifier()
            now = time.monotonic()
            for d in self._open:  # canopen saw the heartbeats until now
                d._last_hb = now

    def _stop_notifier(self) -> None:
        n, self.notifier = self.notifier, None
        self.rx_errors = None
        if self.network is not None:
            self.network.notifier = None
        if n is not None:
            try:
                n.stop(1.0)
            except Exception as exc:  # noqa: BLE001 - a dead bus; the session is ending
                log.warning("%s: stopping the notifier failed: %s", self.where, exc)

    # -- frame routing ------------------------------------------------------------------------
    def owner(self, cob_id: int) -> CanopenDrive | None:
        """The attached drive a frame with ``cob_id`` belongs to (its TPDO COB-IDs first,
        then the node id in the low 7 bits of the predefined connection set), else None."""
        for d in self._open:
            dec = getattr(d, "_decoders", None)
            if dec is not None and cob_id in dec:
                return d
        if cob_id in (L.COB_SYNC, L.COB_NMT):
            return None
        return self._by_node.get(cob_id & 0x7F)

    def log_frame(self, msg: can.Message) -> None:
        """Write ``msg`` to the CAN log of the drive it belongs to (SYNC, NMT broadcasts and
        unknown frames: to every drive's log)."""
        d = self.owner(msg.arbitration_id) if not msg.is_error_frame else None
        if d is not None and d in self._open:
            d._log_frame(msg)
            return
        for d in self._open:
            d._log_frame(msg)

    def _log_received(self, msg: can.Message) -> None:
        self.log_frame(msg)

    def bus_error(self, exc: BaseException, doing: str) -> DriveBusError:
        """The DriveBusError of a transport failure; every attached drive is dead."""
        for d in self._open:
            d._dead = True
        return DriveBusError(f"{self.where}: bus error while {doing}: {describe_error(exc)}")

    def _route_other(self, msg: can.Message, *, late: bool, trigger: CanopenDrive) -> None:
        """A frame that is not a TPDO of this cycle: to its drive's ``_other_frame`` (unknown
        ones to the trigger's, as a single drive counts them); what it raises is kept for that
        drive's ``sample()``."""
        d = self.owner(msg.arbitration_id) if not (msg.is_error_frame or
                                                   msg.is_remote_frame) else None
        if d is None or d not in self._open:
            self.stats["unrouted"] += 1
            d = trigger
        try:
            d._other_frame(msg, late=late)
        except DriveError as exc:
            self._errors.setdefault(d, exc)

    # -- the cycle ----------------------------------------------------------------------------
    def exchange(self, drive: CanopenDrive) -> tuple:
        """``drive``'s part of this cycle (see the module docstring): its result when another
        drive's ``sample()`` already ran the exchange, else a new exchange (one SYNC)."""
        err = self._errors.pop(drive, None)
        if err is not None:
            self._results.pop(drive, None)
            raise err
        if drive in self._results:
            return self._results.pop(drive)
        self._cycle(drive)
        err = self._errors.pop(drive, None)
        res = self._results.pop(drive, None)
        if err is not None:
            raise err
        return res

    def skip(self, cycles: int) -> None:
        """``cycles`` cycle boundaries passed without a SYNC (real-time overrun): the counter
        advances once per gap (the nodes advance their plants over it)."""
        if not self._skipped and self._sync_count:
            self._sync_count = L.next_sync_counter(self._sync_count, cycles)
        self._skipped = True

    def _owners(self, parts: list[CanopenDrive]) -> dict:
        """TPDO COB-ID -> (drive, decoder) of the cyclic drives; kept while the same drives
        are cyclic (a mapping changes only in the SDO phase, which drops it)."""
        if parts != self._owners_parts:
            self._owners_parts = list(parts)
            self._owners_map = {cob: (d, dec) for d in parts for cob, dec in d._decoders.items()}
        return self._owners_map

    def _cycle(self, trigger: CanopenDrive) -> None:
        bus = self.bus
        if bus is None:
            raise DriveBusError(f"{trigger.where}: the shared bus is not open")
        self.ensure_cyclic()
        self._skipped = False
        results = self._results
        parts = [d for d in self._open if d is trigger or d._cyclic]
        for d in parts:
            d._in_cyclic = True
            results.pop(d, None)
        logging_on = self._logging
        try:
            # frames that came between cycles: heartbeat/EMCY count, TPDOs are late
            backlog: dict | None = None
            msg = bus.recv(0.0)
            if msg is not None:
                late_before = {d: d.stats["late_tpdo"] for d in parts}
                while msg is not None:
                    self._route_other(msg, late=True, trigger=trigger)
                    msg = bus.recv(0.0)
                backlog = {d: d.stats["late_tpdo"] != late_before[d] for d in parts}
            if self.sync_counter:
                self._sync_count = L.next_sync_counter(self._sync_count)
                sync = bytes((self._sync_count,))
            else:
                sync = b""
            sync_msg = can.Message(arbitration_id=L.COB_SYNC, data=sync, is_extended_id=False,
                                   is_rx=False)
            out = []
            senders = []
            for d in parts:
                pending = d._pending_rpdo
                if pending is not None:
                    d._pending_rpdo = None
                    out.append(pending)
                    senders.append(d)
            out.append(sync_msg)
            try:
                send_batch(bus, out)
            except TRANSPORT_ERRORS as exc:
                raise self.bus_error(exc, "sending the RPDOs and SYNC") from None
            self.stats["syncs"] += 1
            if logging_on:
                for d, m in zip(senders, out):
                    if d._logger is not None:
                        d._log_frame(m)
                for d in parts:
                    if d._logger is not None:
                        d._log_frame(sync_msg)
            got = dict.fromkeys(parts, 0)
            waiting = len(parts)
            owners = self._owners(parts)
            deadline = time.monotonic() + max(d.feedback_timeout_s for d in parts)
            while waiting:
                msg = recv_before(bus, deadline)
                if msg is None:
                    break
                hit = owners.get(msg.arbitration_id)
                if hit is None or msg.is_remote_frame or msg.is_error_frame:
                    self._route_other(msg, late=False, trigger=trigger)
                    continue
                d, dec = hit
                if d._logger is not None:
                    d._log_frame(msg)
                if len(msg.data) < dec.struct.size:
                    continue
                raw = d._raw
                for o, v in zip(dec.objects, dec.struct.unpack_from(msg.data)):
                    raw[o] = v
                before = got[d]
                bits = before | dec.bit
                if bits != before:
                    got[d] = bits
                    if bits == d._all_bits:
                        waiting -= 1
        except TRANSPORT_ERRORS as exc:
            raise self.bus_error(exc, "receiving") from None
        count = self._sync_count
        for d in parts:
            d._sync_count = count
            try:
                results[d] = d._finish_cycle(got[d], backlog[d] if backlog else False)
            except DriveError as exc:
                self._errors.setdefault(d, exc)


__all__ = ["SharedCanopenBus"]
