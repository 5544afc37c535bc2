"""The CiA 402 master's CANopen transport, on any python-can bus.

Set-up goes through canopen's SDO client and NMT master, the cycle through raw frames: SYNC
out, this cycle's TPDOs in (decoded with ``struct.Struct`` compiled from the drive's mapping),
RPDO1 (controlword + target torque) per command. How the bus changes hands between the two
phases, the batching on socketcand and the error rules: ``docs/canopen.md``. Several drives on
one bus (a bilateral session's two nodes) attach to a
:class:`drivers.canopen_network.SharedCanopenBus` instead: one bus, one Network, one SYNC per
cycle, frames routed by COB-ID (``docs/bilateral.md``, "Backends").
"""
from __future__ import annotations

import logging
import struct
import threading
import time
from pathlib import Path

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.canopen_network import SharedCanopenBus
from drivers.cia402_drive import Cia402Drive
from drivers.protocol import cia301 as L
from drivers.protocol.can_bus import (
    TRANSPORT_ERRORS,
    batches_writes,
    bus_description,
    connection_closed,
    describe_error,
    open_bus,
    recv_before,
    send_batch,
)
from drivers.protocol.cia402 import Cw
from drivers.protocol.drive import DriveBusError, DriveError, DriveTimeout, Feedback

log = logging.getLogger("drivers.canopen")


class _SdoAbortLogFilter(logging.Filter):
    """canopen logs an SDO transfer it aborts itself (a timed-out upload or download) at ERROR;
    the drive then raises its own error naming the object and the node, so that line is a
    debug one: shown only when canopen's logger is at DEBUG (``hil -vv``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if not str(record.msg).startswith("Transfer aborted by client"):
            return True
        if not logging.getLogger(record.name).isEnabledFor(logging.DEBUG):
            return False
        record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return True


_SDO_LOG = logging.getLogger("canopen.sdo.client")
if not any(isinstance(f, _SdoAbortLogFilter) for f in _SDO_LOG.filters):
    _SDO_LOG.addFilter(_SdoAbortLogFilter())

#: objects the TPDOs must carry, and those used when present
REQUIRED_TPDO_OBJECTS = ((0x6041, 0), (0x6064, 0))
REQUIRED_RPDO_OBJECTS = ((0x6040, 0), (0x6071, 0))

_STATS = ("cycles", "missed", "late_tpdo", "backlog", "mismatched", "partial", "heartbeats",
          "emcy", "other_frames")


class _Network(canopen.Network):
    """canopen's Network, logging every frame it sends to the drive's CAN log."""

    def __init__(self, bus: can.BusABC, log_frame, bus_error) -> None:
        super().__init__(bus)
        self._log_frame = log_frame
        self._bus_error = bus_error

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        if not self.bus:
            raise RuntimeError("Not connected to CAN bus")
        msg = can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data,
                          is_remote_frame=remote, is_rx=False)
        try:
            with self.send_lock:
                self.bus.send(msg)
        except TRANSPORT_ERRORS as exc:
            raise self._bus_error(exc, f"sending 0x{can_id:03X}") from None
        self._log_frame(msg)
        self.check()

    def check(self) -> None:
        """canopen's check of the notifier thread, its transport error as a bus error."""
        try:
            super().check()
        except TRANSPORT_ERRORS as exc:
            raise self._bus_error(exc, "receiving") from None


class _BusErrorListener(can.Listener):
    """Keeps the notifier thread from dying with a traceback on a failed bus: the error is kept
    (for the SDO call that then times out) and the thread waits its poll period before the
    next ``recv``, so a dead bus is not polled in a hot loop."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.error: BaseException | None = None

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        self.error = exc
        time.sleep(self.period_s)


class _TpdoDecoder:
    __slots__ = ("bit", "struct", "objects", "number")

    def __init__(self, bit: int, pdo: L.PdoMap) -> None:
        self.bit = bit
        self.number = pdo.number
        self.struct, self.objects = L.compile_map(pdo.entries)


class CanopenDrive(Cia402Drive):
    """A CiA 402 drive in CST mode on a python-can bus (see the module docstring).

    bus_cfg: the drive file's ``bus`` section (interface, channel, bitrate, options); bus: an
    open python-can bus to use instead (not shut down by :meth:`close`); eds: the drive's EDS
    (the sizes of ``sdo_writes`` without one; empty: none); sdo_writes: ``drive.sdo`` entries
    (index, subindex, value, size), written in order at set-up; sync_counter: SYNC carries the
    CiA 301 counter; can_log: a path, every frame sent and received is written with
    python-can's writer for its suffix (.asc .blf .log .csv ...); network: a
    :class:`drivers.canopen_network.SharedCanopenBus` this node shares with other drives (one
    bus, one canopen Network, one SYNC per cycle; ``bus_cfg``/``bus`` are then the shared
    object's). Times in seconds, forces in N.
    """

    kind = "canopen"

    def __init__(self, *, sample_time_s: float, force_limit_N: float, bus_cfg, node_id: int,
                 rated_force_N: float, counts_per_m: float, eds: str = "",
                 sdo_writes: tuple = (), heartbeat_period_s: float = 0.1,
                 heartbeat_timeout_s: float = 0.35, sdo_timeout_s: float = 0.5,
                 feedback_timeout_s: float = 0.05, sync_counter: bool = False,
                 pdo: str = "keep", restore_pdo: bool = False,
                 bus: can.BusABC | None = None,
                 can_log: str | Path | None = None,
                 network: SharedCanopenBus | None = None) -> None:
        super().__init__(sample_time_s=sample_time_s, force_limit_N=force_limit_N,
                         rated_force_N=rated_force_N, counts_per_m=counts_per_m,
                         heartbeat_period_s=heartbeat_period_s,
                         heartbeat_timeout_s=heartbeat_timeout_s, sdo_timeout_s=sdo_timeout_s,
                         feedback_timeout_s=feedback_timeout_s, stats=_STATS)
        self.bus_cfg = bus_cfg
        self.node_id = int(node_id)
        self.eds = str(eds) if eds else ""
        self.sdo_writes = tuple(sdo_writes)
        self.sync_counter = bool(sync_counter)
        if pdo not in ("keep", "auto"):
            raise ValueError(f"drive.pdo must be keep or auto, got {pdo!r}")
        #: auto: write the session's PDO mapping at set-up (drivers.pdo_auto); keep: use the drive's
        self.pdo = pdo
        self.restore_pdo = bool(restore_pdo)
        self._pdo_originals: list = []  # what auto-mapping replaced, put back on close
        self._sync_count = 0
        self.can_log = str(can_log) if can_log else None
        self._given_bus = bus
        self._bus: can.BusABC | None = None
        self._network: _Network | None = None
        self._node: canopen.RemoteNode | None = None
        self._notifier: can.Notifier | None = None
        self._logger: can.Listener | None = None
        self._log_lock = threading.Lock()
        self._pending_rpdo: can.Message | None = None  # held for the next SYNC (batching)
        self._batch = False
        self._rx_errors: _BusErrorListener | None = None
        #: the bus shared with other drives (None: this drive's own bus)
        self._shared = network
        self._in_cyclic = False  # shared bus: this drive's last phase was the cyclic one
        self._reset_cyclic_state()
        if network is not None:
            network.attach(self)

    @classmethod
    def from_config(cls, cfg, *, bus: can.BusABC | None = None,
                    can_log: str | Path | None = None,
                    network: SharedCanopenBus | None = None, **_: object) -> CanopenDrive:
        d = cfg.drive
        return cls(sample_time_s=cfg.sample_time_s, force_limit_N=cfg.safety.force_limit_N,
                   bus_cfg=d.bus, node_id=d.node_id, rated_force_N=d.rated_force_N,
                   counts_per_m=d.counts_per_m, eds=d.eds, sdo_writes=d.sdo,
                   heartbeat_period_s=d.heartbeat_period_s,
                   heartbeat_timeout_s=d.heartbeat_timeout_s, sdo_timeout_s=d.sdo_timeout_s,
                   feedback_timeout_s=d.feedback_timeout_s, sync_counter=d.sync_counter,
                   pdo=getattr(d, "pdo", "keep"), restore_pdo=getattr(d, "restore_pdo", False),
                   bus=bus, can_log=can_log, network=network)

    @property
    def where(self) -> str:
        """``CANopen node N on interface:channel`` for messages."""
        if self._given_bus is not None:
            return f"CANopen node {self.node_id} on {self._given_bus.channel_info}"
        return f"CANopen node {self.node_id} on {bus_description(self.bus_cfg)}"

    @property
    def _link_up(self) -> bool:
        return self._network is not None

    @property
    def _cyclic_phase(self) -> bool:
        """The cyclic phase: the bus is read by the exchange, not by the SDO notifier."""
        if self._shared is not None:
            return self._in_cyclic
        return self._notifier is None

    def _reset_cyclic_state(self) -> None:
        self._raw: dict[tuple[int, int], int] = {}
        self._last_hb = time.monotonic()
        self._hb_state = L.HB_OPERATIONAL
        self._fb = Feedback()

    # -- frames ---------------------------------------------------------------------------------
    def _log_frame(self, msg: can.Message) -> None:
        lg = self._logger
        if lg is None:
            return
        if not msg.timestamp:
            msg.timestamp = time.time()
        # one channel for the whole log: writers turn a channel *name* into a number (BLF packs
        # it into 16 bits: "hil-12345678" would not fit)
        msg.channel = None
        with self._log_lock:
            lg.on_message_received(msg)

    def _bus_error(self, exc: BaseException, doing: str) -> DriveBusError:
        """The DriveBusError for a transport exception ``exc`` raised while ``doing``."""
        self._dead = True
        return DriveBusError(f"{self.where}: bus error while {doing}: {describe_error(exc)}")

    def _closed_error(self, doing: str) -> DriveBusError | None:
        """A DriveBusError when the bus connection is gone (socketcand: the server closed it;
        the SDO notifier saw a transport error), else None."""
        if connection_closed(self._bus):
            self._dead = True
            return DriveBusError(f"{self.where}: bus error while {doing}: the server closed the "
                                 "connection")
        err = self._rx_errors.error if self._rx_errors is not None else None
        if err is not None:
            return self._bus_error(err, doing)
        return None

    def _send(self, cob_id: int, data: bytes = b"") -> None:
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, is_rx=False)
        try:
            self._bus.send(msg)
        except TRANSPORT_ERRORS as exc:
            raise self._bus_error(exc, f"sending 0x{cob_id:03X}") from None
        if self._logger is not None:
            self._log_frame(msg)

    def _send_with_pending(self, msg: can.Message) -> None:
        """Send the held RPDO (if any) and ``msg`` in one write."""
        pending, self._pending_rpdo = self._pending_rpdo, None
        msgs = (pending, msg) if pending is not None else (msg,)
        try:
            send_batch(self._bus, msgs)
        except TRANSPORT_ERRORS as exc:
            raise self._bus_error(exc, f"sending 0x{msg.arbitration_id:03X}") from None
        if self._logger is not None:
            for m in msgs:
                self._log_frame(m)

    # -- phases ---------------------------------------------------------------------------------
    def _ensure_sdo(self) -> None:
        if self._shared is not None:
            self._in_cyclic = False
            self._rx_errors = self._shared.ensure_sdo(lambda: _BusErrorListener(0.02))
            return
        if self._notifier is None:
            listeners = list(self._network.listeners)
            if self._logger is not None:
                listeners.append(self._log_frame)
            self._rx_errors = _BusErrorListener(0.02)
            listeners.append(self._rx_errors)
            self._notifier = can.Notifier(self._bus, listeners, timeout=0.02)
            self._network.notifier = self._notifier

    def _ensure_cyclic(self) -> None:
        if self._shared is not None:
            self._shared.ensure_cyclic()
            self._in_cyclic = True
            self._rx_errors = None
            return
        if self._notifier is not None:
            self._notifier.stop(1.0)
            self._notifier = None
            self._rx_errors = None
            self._network.notifier = None
            self._last_hb = time.monotonic()  # canopen saw the heartbeats until now

    def _start_cyclic(self, sw: int) -> None:
        self._ensure_cyclic()
        self._reset_cyclic_state()  # the heartbeat consumer starts now
        self._raw[(0x6041, 0)] = sw  # until a TPDO brings one
        self._send_rpdo(Cw.ENABLE_OPERATION, 0)

    def _leave_cyclic(self) -> None:
        self._pending_rpdo = None
        if self._cyclic_phase:  # zero torque and disable voltage at once
            try:
                self._send_rpdo(Cw.DISABLE_VOLTAGE, 0, now=True)
            except DriveBusError as exc:
                log.warning("%s: RPDO send failed: %s", self.where, exc)

    # -- objects (SDO) --------------------------------------------------------------------------
    def _read(self, index: int, sub: int, fmt: str, *, missing_ok: bool = False):
        self._ensure_sdo()
        try:
            data = self._node.sdo.upload(index, sub)
        except SdoCommunicationError:
            raise self._sdo_failed("reading", index, sub) from None
        except SdoAbortedError as exc:
            return self._aborted("reading", index, sub, exc.code, missing_ok=missing_ok)
        return self._unpack(fmt, data)

    def _sdo_failed(self, doing: str, index: int, sub: int) -> DriveError:
        """The error of an SDO transfer that got no answer: the bus error when the connection
        is gone, else the timeout."""
        closed = self._closed_error(f"{doing} 0x{index:04X}:{sub:02X}")
        return closed if closed is not None else self._no_answer(doing, index, sub)

    def _write(self, index: int, sub: int, fmt: str, value: int, why: str = "") -> None:
        self._ensure_sdo()
        try:
            self._node.sdo.download(index, sub, struct.pack(fmt, value))
        except SdoCommunicationError:
            raise self._sdo_failed("writing", index, sub) from None
        except SdoAbortedError as exc:
            self._aborted("writing", index, sub, exc.code, value=value, why=why)

    def _controlword(self, cw: int) -> None:
        """By SDO: acknowledged, and acted on at once even by a drive that applies synchronous
        RPDO data only at the next SYNC."""
        self._write(0x6040, 0, "<H", cw)

    def _statusword(self) -> int:
        return self._read(0x6041, 0, "<H")

    def _zero_torque(self, offset: bool) -> None:
        self._write(0x6071, 0, "<h", 0)
        if offset and (0x60B2, 0) in self.rpdo.objects:
            self._write(0x60B2, 0, "<h", 0)

    # -- set-up ---------------------------------------------------------------------------------
    def _open(self) -> None:
        self._dead = False
        if self._shared is not None:
            self._open_shared()
            return
        self._bus = self._given_bus if self._given_bus is not None else open_bus(self.bus_cfg)
        self._batch = batches_writes(self._bus)
        self._pending_rpdo = None
        try:
            if self.can_log:
                self._logger = can.Logger(self.can_log)
            self._network = _Network(self._bus, self._log_frame, self._bus_error)
            self._add_node()
        except BaseException:
            self._close()  # a mapping already written is put back (drive.restore_pdo)
            raise

    def _open_shared(self) -> None:
        """``_open`` on a :class:`SharedCanopenBus`: its bus and Network, this node added."""
        shared = self._shared
        assert shared is not None
        self._pending_rpdo = None
        self._in_cyclic = False
        try:
            if self.can_log:
                self._logger = can.Logger(self.can_log)
            self._bus, self._network = shared.acquire(
                self, lambda bus: _Network(bus, shared.log_frame, shared.bus_error))
            self._batch = batches_writes(self._bus)
            self._add_node()
        except BaseException:
            self._close()
            raise

    def _add_node(self) -> None:
        """This drive's RemoteNode on the Network (its object dictionary: the EDS, or none),
        reached by SDO, then configured."""
        od = self.eds or canopen.ObjectDictionary()
        self._node = canopen.RemoteNode(self.node_id, od)
        self._network.add_node(self._node)
        self._node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
        self._ensure_sdo()
        self._configure()

    def _identify(self) -> None:
        """Device type (402), identity, NMT pre-operational, the ``drive.sdo`` writes."""
        try:
            devtype = self._read(0x1000, 0, "<I")
        except DriveTimeout as exc:
            raise DriveTimeout(f"{exc}: is drive.node_id = {self.node_id} right, is the drive on "
                               "this bus and powered?") from None
        if devtype & 0xFFFF != 402:
            raise DriveError(f"{self.where}: device type 0x{devtype:08X} is not a CiA 402 drive")
        for sub, name in ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial")):
            v = self._read(0x1018, sub, "<I", missing_ok=True)
            if v is not None:
                self.identity[name] = v
        log.info("%s: CiA 402 device 0x%08X, identity %s", self.where, devtype,
                 {k: f"0x{v:08X}" for k, v in self.identity.items()})
        self._node.nmt.send_command(L.NMT_PRE_OPERATIONAL)
        for w in self.sdo_writes:
            self._write_setting(w)

    def _write_setting(self, w) -> None:
        """One ``drive.sdo`` entry, its size from the entry or else from the EDS."""
        size = w.size
        if size == 0:
            var = self._node.object_dictionary.get_variable(w.index, w.subindex)
            if var is None or not var.fixed_size:
                raise DriveError(f"drive.sdo: 0x{w.index:04X}:{w.subindex:02X} is not in the "
                                 f"EDS {self.eds or '(none given)'}: give its size")
            size = len(var) // 8
        fmt = ({1: "b", 2: "h", 4: "i"} if w.value < 0 else {1: "B", 2: "H", 4: "I"}).get(size)
        if fmt is None:
            raise DriveError(f"drive.sdo: size {size} of 0x{w.index:04X}:{w.subindex:02X} "
                             "is not 1, 2 or 4 bytes")
        try:
            struct.pack("<" + fmt, w.value)
        except struct.error:
            raise DriveError(f"drive.sdo: value {w.value} does not fit the {size} bytes of "
                             f"0x{w.index:04X}:{w.subindex:02X}") from None
        self._write(w.index, w.subindex, "<" + fmt, w.value, " (drive.sdo)")

    def _operational(self) -> None:
        self._node.nmt.send_command(L.NMT_START)

    def _read_pdo(self, com: int, mapi: int, number: int, kind: str) -> L.PdoMap | None:
        cob_raw = self._read(com, 1, "<I", missing_ok=True)
        if cob_raw is None:
            return None
        valid = not cob_raw & L.COB_ID_INVALID
        if not valid:
            return L.PdoMap(number, cob_raw & 0x7FF, False)
        tt = self._read(com, 2, "<B")
        n = self._read(mapi, 0, "<B")
        entries = tuple(self._read(mapi, i, "<I") for i in range(1, n + 1))
        if tt != 1:
            self._write(com, 2, "<B", 1, " (transmission type 1: every SYNC)")
            tt = 1
        try:
            L.compile_map(entries)
        except ValueError as exc:
            raise DriveError(f"{self.where}: {kind}{number} mapping not usable: {exc}") from None
        return L.PdoMap(number, cob_raw & 0x7FF, True, tt, entries)

    def _auto_map(self) -> None:
        """``drive.pdo: auto``: write the session's mapping (:mod:`drivers.pdo_auto`)."""
        from drivers import pdo_auto

        self._pdo_originals = []  # filled before the first write: a failure there is undone
        try:
            pdo_auto.auto_map(self._read, self._write, self.node_id,
                              self.identity.get("vendor_id"), self._pdo_originals)
        except ValueError as exc:
            raise DriveError(f"{self.where}: drive.pdo auto: {exc}") from None
        log.info("%s: PDOs remapped (%d written)", self.where, len(self._pdo_originals))

    def _restore_pdos(self) -> None:
        """``drive.restore_pdo``: the drive's own mapping back (pre-operational first)."""
        originals, self._pdo_originals = self._pdo_originals, []
        if not (self.restore_pdo and originals) or self._dead or self._network is None:
            return
        from drivers import pdo_auto

        try:
            self._ensure_sdo()
            self._node.nmt.send_command(L.NMT_PRE_OPERATIONAL)
            pdo_auto.restore(self._write, originals)
            log.info("%s: the drive's PDO mapping restored", self.where)
        except DriveError as exc:
            log.warning("%s: restoring the PDO mapping failed: %s", self.where, exc)

    def _map_cyclic(self) -> None:
        """Read the drive's PDO mapping by SDO (after writing it: ``drive.pdo: auto``), set
        transmission type 1, compile the codecs."""
        if self.pdo == "auto":
            self._auto_map()
        self.rpdo: L.PdoMap | None = None
        for i in range(4):
            pdo = self._read_pdo(0x1400 + i, 0x1600 + i, i + 1, "RPDO")
            if pdo is None:
                break
            if pdo.enabled and all(o in pdo.objects for o in REQUIRED_RPDO_OBJECTS):
                self.rpdo = pdo
                break
        if self.rpdo is None:
            raise DriveError(f"{self.where}: no valid RPDO maps controlword 0x6040 and target "
                             "torque 0x6071 (drive.pdo: auto writes the mapping)")
        st, objs = L.compile_map(self.rpdo.entries)
        self._rpdo_struct = st
        self._rpdo_cob = self.rpdo.cob_id
        self._rpdo_vals = [0] * len(objs)
        self._i_cw = objs.index((0x6040, 0))
        self._i_tq = objs.index((0x6071, 0))
        self.tpdos: list[L.PdoMap] = []
        for i in range(4):
            pdo = self._read_pdo(0x1800 + i, 0x1A00 + i, i + 1, "TPDO")
            if pdo is None:
                break
            if pdo.enabled and pdo.entries:
                self.tpdos.append(pdo)
        carried = {o for p in self.tpdos for o in p.objects}
        missing = [o for o in REQUIRED_TPDO_OBJECTS if o not in carried]
        if missing:
            raise DriveError(f"{self.where}: the TPDOs do not carry "
                             f"{', '.join(f'0x{i:04X}' for i, _ in missing)} (drive.pdo: auto "
                             "writes the mapping)")
        self._decoders = {p.cob_id: _TpdoDecoder(1 << k, p) for k, p in enumerate(self.tpdos)}
        self._all_bits = (1 << len(self.tpdos)) - 1
        #: the TPDOs that carry the statusword: the state is checked only when one came
        self._sw_bits = sum(d.bit for d in self._decoders.values() if (0x6041, 0) in d.objects)
        self._has_contact = (0x2001, 0) in carried
        log.info("%s: RPDO 0x%03X %s, TPDOs %s", self.where, self._rpdo_cob,
                 [f"0x{e:08X}" for e in self.rpdo.entries],
                 {f"0x{p.cob_id:03X}": [f"0x{e:08X}" for e in p.entries] for p in self.tpdos})

    # -- cycles ---------------------------------------------------------------------------------
    def _send_rpdo(self, cw: int, pm: int, *, now: bool = False) -> None:
        """RPDO with controlword ``cw`` and target torque ``pm`` [per mille]; on a batching bus
        in the cyclic phase it is held for the next SYNC unless ``now``."""
        vals = self._rpdo_vals
        vals[self._i_cw] = cw
        vals[self._i_tq] = pm
        data = self._rpdo_struct.pack(*vals)
        if self._batch and not now and self._cyclic_phase:
            self._pending_rpdo = can.Message(arbitration_id=self._rpdo_cob, data=data,
                                             is_extended_id=False, is_rx=False)
            return
        self._pending_rpdo = None
        self._send(self._rpdo_cob, data)

    def _target(self, pm: int) -> None:
        self._send_rpdo(Cw.ENABLE_OPERATION, pm)

    def _exchange(self):
        if self._shared is not None:  # one SYNC for every node on the bus
            self._ensure_cyclic()
            return self._shared.exchange(self)
        self._ensure_cyclic()
        try:
            return self._cycle()
        except TRANSPORT_ERRORS as exc:
            raise self._bus_error(exc, "receiving") from None

    def _cycle(self):
        bus = self._bus
        decoders = self._decoders
        raw = self._raw
        # frames that came between cycles: heartbeat/EMCY count, TPDOs are late
        late_before = self.stats["late_tpdo"]
        while (msg := bus.recv(0.0)) is not None:
            self._other_frame(msg, late=True)
        # TPDOs carry no SYNC counter: with a backlog of late ones, the next set may belong to
        # an older SYNC too, so this cycle's values are not trusted as a fresh measurement
        backlog = self.stats["late_tpdo"] != late_before
        if self.sync_counter:
            self._sync_count = L.next_sync_counter(self._sync_count)
            sync = bytes((self._sync_count,))
        else:
            sync = b""
        self._send_with_pending(can.Message(arbitration_id=L.COB_SYNC, data=sync,
                                            is_extended_id=False, is_rx=False))
        got = 0
        deadline = time.monotonic() + self.feedback_timeout_s
        while got != self._all_bits:
            msg = recv_before(bus, deadline)
            if msg is None:
                break
            dec = decoders.get(msg.arbitration_id)
            if dec is None or msg.is_remote_frame or msg.is_error_frame:
                self._other_frame(msg, late=False)
                continue
            if self._logger is not None:
                self._log_frame(msg)
            if len(msg.data) < dec.struct.size:
                continue
            for o, v in zip(dec.objects, dec.struct.unpack_from(msg.data)):
                raw[o] = v
            got |= dec.bit
        return self._finish_cycle(got, backlog)

    def _finish_cycle(self, got: int, backlog: bool):
        """The counters and the ``_exchange`` tuple of one cycle whose TPDOs ``got`` (bits of
        the decoders) came in; ``backlog``: late TPDOs were drained before the SYNC."""
        raw = self._raw
        self.stats["cycles"] += 1
        if got != self._all_bits:
            closed = self._closed_error("waiting for the TPDOs")
            if closed is not None:
                raise closed
            if got:
                self.stats["partial"] += 1
        fresh = got == self._all_bits and not backlog
        if backlog:
            self.stats["backlog"] += 1
        echo = raw.get(L.SYNC_ECHO) if self.sync_counter else None
        if fresh and echo and echo != self._sync_count:
            # the drive echoes the SYNC counter (0x2004): these values belong to another SYNC
            fresh = False
            self.stats["mismatched"] += 1
        if not fresh:
            self.stats["missed"] += 1
        g = raw.get
        return (g((0x6064, 0), 0), g((0x606C, 0)), g((0x6077, 0)), g((0x2001, 0)),
                g((0x6041, 0), 0), g((0x603F, 0), 0), fresh, bool(got & self._sw_bits))

    def _other_frame(self, msg: can.Message, *, late: bool) -> None:
        if self._logger is not None:
            self._log_frame(msg)
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cid = msg.arbitration_id
        if cid == L.COB_HEARTBEAT + self.node_id and msg.data:
            self._heartbeat(msg.data[0] & 0x7F)
        elif cid == L.COB_EMCY + self.node_id:
            code, reg, _ = L.unpack_emcy(msg.data)
            self._emcy(code, reg)
        elif cid in self._decoders and late:
            self.stats["late_tpdo"] += 1
        else:
            self.stats["other_frames"] += 1

    def _skip(self, cycles: int) -> None:
        # With the SYNC counter the drive sees the gap and advances its plant over it.
        if self._shared is not None:
            self._shared.skip(cycles)
            return
        self._sync_count = L.next_sync_counter(self._sync_count, cycles) if self._sync_count else 0

    def _close(self) -> None:
        try:
            self._restore_pdos()
        finally:
            self._release()

    def _release(self) -> None:
        self._pending_rpdo = None
        if self._shared is not None:
            self._release_shared()
            return
        if self._notifier is not None:
            try:
                self._notifier.stop(1.0)
            except Exception as exc:  # noqa: BLE001 - a dead bus; the session is ending
                log.warning("%s: stopping the notifier failed: %s", self.where, exc)
            self._notifier = None
        if self._network is not None:
            self._network.notifier = None
            for nid in list(self._network.nodes):
                del self._network[nid]
            self._network.bus = None
            self._network = None
        self._node = None
        if self._bus is not None and self._given_bus is None:
            try:
                self._bus.shutdown()
            except Exception as exc:  # noqa: BLE001 - a dead bus; the session is ending
                log.warning("%s: bus shutdown failed: %s", self.where, exc)
        self._bus = None
        self._stop_logger()

    def _release_shared(self) -> None:
        shared = self._shared
        assert shared is not None
        self._rx_errors = None
        self._in_cyclic = False
        if self._network is not None:
            shared.release(self)
        self._network = None
        self._node = None
        self._bus = None
        self._stop_logger()

    def _stop_logger(self) -> None:
        """Stop and drop the ``can_log`` logger, if any."""
        if self._logger is not None:
            with self._log_lock:
                self._logger.stop()
            self._logger = None

    def truth(self) -> dict:
        """Ground truth the drive reports: the contact force [N] when 0x2001 is mapped."""
        if getattr(self, "_has_contact", False):
            return {"f_ext": self._fb.contact_force_N}
        return {}


__all__ = ["CanopenDrive"]
