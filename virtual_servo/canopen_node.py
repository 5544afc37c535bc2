"""The virtual servo as a CiA 402 node on any python-can bus (cyclic synchronous torque, mode 10).

One reader (a :class:`can.Notifier` thread, or the sender's thread on ``hilsync``) decodes SYNC,
RPDOs and NMT directly with precompiled structs; SDO requests go to a :class:`canopen.LocalNode`
over ``virtual_servo.eds`` whose callbacks expose the live drive state; a second thread sends the
heartbeat and runs the SYNC watchdog. The cycle, the faults and remapping: ``docs/canopen.md``.
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import can
import canopen
from canopen.sdo import SdoAbortedError

from drivers.protocol import cia301 as L
from drivers.protocol.can_bus import TRANSPORT_ERRORS, connection_closed, describe_error, send_batch
from drivers.protocol.cia301 import (
    ABORT_DEVICE_STATE,
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_VALUE_RANGE,
)
from drivers.protocol.cia402 import Mode, State
from virtual_servo.drive_core import DriveCoreView, VirtualDriveCore
from virtual_servo.lifecycle import stop_on_signals
from virtual_servo.syncbus import SyncBus

log = logging.getLogger("virtual_servo.canopen")

EDS_PATH = Path(__file__).with_name("virtual_servo.eds")

class _Pdo:
    """Mirror of one PDO's communication and mapping parameters, and its compiled form."""

    __slots__ = ("number", "cob_raw", "trans_type", "count", "entries", "struct", "objects",
                 "countdown")

    def __init__(self, number: int, cob_raw: int, trans_type: int, count: int, entries: list[int]):
        self.number = number
        self.cob_raw = cob_raw
        self.trans_type = trans_type
        self.count = count
        self.entries = entries
        self.struct: Any = None  # a struct.Struct once compiled
        self.objects: tuple = ()
        self.countdown = trans_type
        self.compile()

    @property
    def valid(self) -> bool:
        return not self.cob_raw & L.COB_ID_INVALID

    @property
    def cob_id(self) -> int:
        return self.cob_raw & 0x7FF

    def compile(self) -> None:
        self.struct, self.objects = L.compile_map(self.entries[:self.count])


class VirtualServoNode(DriveCoreView):
    """A CiA 402 CST drive around a :class:`virtual_servo.Plant`, on a python-can bus.

    bus: an open python-can bus (the caller owns it; :meth:`close` does not shut it down);
    node_id: 1..127; plant: the plant, advanced one ``sample_time_s`` [s] per SYNC;
    rated_force_N: 0x6076, the per-mille base [N]; counts_per_m: encoder scaling [counts/m];
    heartbeat_period_s: initial 0x1017 [s] (0 = off); sync_lost_periods: initial 0x2003;
    sync_lost_min_s: floor of the SYNC watchdog time [s] (the host can pause 100+ ms);
    overload_time_s: initial 0x2002 [s] (0 = off).

    od_defaults: (index, subindex) -> value replacing the EDS default before the node boots
    (a node without CST in 0x6502, another default PDO mapping: tests of a master's probe and
    remapping).

    The node boots at once (boot-up frame, then PRE-OPERATIONAL) and runs until :meth:`close`.
    """

    def __init__(self, bus: can.BusABC, node_id: int, plant, sample_time_s: float,
                 rated_force_N: float, counts_per_m: float, *, heartbeat_period_s: float = 0.1,
                 sync_lost_periods: int = 100, sync_lost_min_s: float = 0.5,
                 overload_time_s: float = 0.0, eds: str | Path | None = None,
                 od_defaults: dict[tuple[int, int], int] | None = None) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node_id must be 1..127, got {node_id}")
        if not sample_time_s > 0 or not rated_force_N > 0 or not counts_per_m > 0:
            raise ValueError("sample_time_s, rated_force_N and counts_per_m must be > 0")
        self.bus = bus
        self.node_id = node_id
        #: the first transport failure of a send (None while the bus works)
        self.bus_error: str | None = None
        self.sync_lost_min_s = float(sync_lost_min_s)
        self._lock = threading.RLock()
        self._closed = False

        self._od_node = canopen.LocalNode(node_id, str(eds or EDS_PATH))
        od = self._od_node.object_dictionary
        for (index, sub), value in (od_defaults or {}).items():
            obj = od[index]
            (obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]).default \
                = value
        # The NMT slave of LocalNode would start its own heartbeat on a 0x1017 write: this node
        # runs NMT and heartbeat itself, so drop that callback.
        try:
            self._od_node._write_callbacks.remove(self._od_node.nmt.on_write)
        except (AttributeError, ValueError):  # pragma: no cover - other canopen versions
            pass
        self._od_node.add_read_callback(self._on_sdo_read)
        self._od_node.add_write_callback(self._on_sdo_write)
        self._network = canopen.Network(bus)  # no notifier: frames come from our listener
        self._network.add_node(self._od_node)

        #: counters: syncs, steps, rpdo, tpdo, sdo, errors, emcy, rpdo_length_errors
        self.stats = dict.fromkeys(("syncs", "steps", "rpdo", "tpdo", "sdo", "emcy", "errors",
                                    "rpdo_length_errors", "send_errors", "sync_repeated"), 0)
        # drive state (the plant drifts with zero motor force outside Operation Enabled)
        self._core = core = VirtualDriveCore(
            plant, sample_time_s, rated_force_N, counts_per_m,
            mode=int(od[0x6060].default or 0), max_torque_pm=int(od[0x6072].default),
            overload_ms=int(round(overload_time_s * 1000)), brake_when_disabled=False,
            emcy=self._send_emcy, stats=self.stats, log=log, name=f"node {node_id}")
        self._cycle_us = core.period_us()
        self._hb_ms = int(round(heartbeat_period_s * 1000))
        self._sync_lost_periods = int(sync_lost_periods)
        self._sync_counter = 0
        self._nmt = L.HB_BOOTUP
        self._heartbeat_on = True
        self._rpdo = [self._pdo_from_od(od, 0x1400 + i, 0x1600 + i, i + 1)
                      for i in range(4) if 0x1400 + i in od]
        self._tpdo = [self._pdo_from_od(od, 0x1800 + i, 0x1A00 + i, i + 1)
                      for i in range(4) if 0x1800 + i in od]
        self._rpdo_setters = {
            (0x6040, 0): core.apply_controlword,
            (0x6071, 0): core.set_target,
            (0x60B2, 0): core.set_offset,
            (0x6060, 0): core.set_mode,
            (0x6072, 0): core.set_max_torque,
        }
        self._cob_sync = L.COB_SYNC
        self._cob_nmt = L.COB_NMT
        self._cob_sdo = L.COB_SDO_RX + node_id
        self._cob_hb = L.COB_HEARTBEAT + node_id
        self._cob_emcy = L.COB_EMCY + node_id
        #: on ``hilsync`` the bus is filtered to the frames this node acts on (the other nodes'
        #: PDOs of a shared channel are not handed to it)
        self._filter_bus = isinstance(bus, SyncBus)
        self._rebuild_rpdo()

        # boot: boot-up frame, then PRE-OPERATIONAL with heartbeat
        self._send(self._cob_hb, L.heartbeat_payload(L.HB_BOOTUP))
        self._nmt = L.HB_PRE_OPERATIONAL
        self._stop = threading.Event()
        self._timer = threading.Thread(target=self._timer_loop, name=f"servo{node_id}-heartbeat",
                                       daemon=True)
        self._timer.start()
        if hasattr(bus, "set_handler"):  # hilsync: frames handled in the sender's thread
            bus.set_handler(self._on_frame)
            self._notifier = None
        else:
            self._notifier = can.Notifier(bus, [self._on_frame], timeout=0.05)
        log.info("virtual servo node %d up (%s)", node_id, bus.channel_info)

    # -- public (state, statusword, error_code, nmt_state, mode: DriveCoreView) --------------
    @property
    def heartbeat_enabled(self) -> bool:
        return self._heartbeat_on

    @heartbeat_enabled.setter
    def heartbeat_enabled(self, on: bool) -> None:
        """Pause (False) or resume the heartbeat producer, e.g. to test a heartbeat consumer."""
        self._heartbeat_on = bool(on)

    def inject_fault(self, code: int = L.EC_FORCED) -> None:
        """Force the drive into FAULT with EMCY error code ``code``."""
        with self._lock:
            self._core.fault(code)

    def close(self) -> None:
        """Stop the heartbeat/watchdog thread and the bus reader; the bus stays open."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._notifier is not None:
            self._notifier.stop(1.0)
        elif hasattr(self.bus, "set_handler"):
            self.bus.set_handler(None)
        if self._filter_bus:
            self.bus.set_filters(None)
        self._timer.join(1.0)
        self._network.nodes.pop(self.node_id, None)
        self._od_node.remove_network()
        log.info("virtual servo node %d closed", self.node_id)

    def __enter__(self) -> VirtualServoNode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- frames -----------------------------------------------------------------------------
    def _send(self, cob_id: int, data: bytes) -> None:
        self._send_all((can.Message(arbitration_id=cob_id, data=data, is_extended_id=False),))

    def _send_all(self, msgs) -> None:
        """Send ``msgs`` in order, as one write where the bus can; a transport failure is
        counted and kept in :attr:`bus_error` (logged once), never raised."""
        try:
            with self._network.send_lock:
                send_batch(self.bus, msgs)
        except TRANSPORT_ERRORS as exc:
            self.stats["send_errors"] += 1
            if self.bus_error is None:
                self.bus_error = describe_error(exc)
                log.warning("node %d: send 0x%03X failed: %s", self.node_id,
                            msgs[0].arbitration_id, self.bus_error)

    def bus_lost(self) -> str | None:
        """Why the bus is gone (a failed send, the reader's error, a socketcand connection
        the server closed), or None while it works."""
        if self.bus_error is not None:
            return self.bus_error
        exc = self._notifier.exception if self._notifier is not None else None
        if exc is not None:
            return describe_error(exc)
        if connection_closed(self.bus):
            return "the server closed the connection"
        return None

    def _on_frame(self, msg: can.Message) -> None:
        """The one bus callback (notifier thread)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cid = msg.arbitration_id
        try:
            with self._lock:
                if cid == self._cob_sync:
                    self._on_sync(msg.data[0] if len(msg.data) == 1 else 0)
                elif cid in self._rpdo_by_cob:
                    if self._nmt == L.HB_OPERATIONAL:
                        self._on_rpdo(self._rpdo_by_cob[cid], msg.data)
                elif cid == self._cob_sdo:
                    if self._nmt != L.HB_STOPPED:
                        self.stats["sdo"] += 1
                        self._network.notify(cid, msg.data, msg.timestamp)
                elif cid == self._cob_nmt:
                    self._on_nmt(msg.data)
        except Exception:  # never let a bug kill the reader thread silently
            self.stats["errors"] += 1
            log.exception("node %d: error handling frame 0x%03X", self.node_id, cid)

    def _on_rpdo(self, rx: tuple, data: bytearray) -> None:
        st, setters = rx
        if len(data) < st.size:
            self.stats["rpdo_length_errors"] += 1
            return
        self.stats["rpdo"] += 1
        for setter, value in zip(setters, st.unpack_from(data)):
            setter(value)

    def _on_sync(self, counter: int = 0) -> None:
        """One SYNC: advance the plant, then send the TPDOs sampled now.

        A SYNC with a counter byte (CiA 301, 1..240) that skips values means the master missed
        cycles: the plant advances one period per counter step under the latched force, as a
        real drive's own cycle would have. A counter equal to the last one is a repeated SYNC
        (a second SYNC producer on the bus, or a duplicated frame), not a whole turn of 240
        missed cycles: one period, counted in ``stats["sync_repeated"]``.
        """
        periods = 1
        if counter:
            last = self._sync_counter
            if last == counter:
                self.stats["sync_repeated"] += 1
            elif last:
                periods = L.sync_counter_steps(last, counter)
            self._sync_counter = counter
        core = self._core
        core.sync_counter = counter
        core.last_sync = time.monotonic()
        self.stats["syncs"] += 1
        core.sync_step(core.cst_enabled and self._nmt == L.HB_OPERATIONAL, periods)
        if self._nmt == L.HB_OPERATIONAL:
            vals = None
            out = []
            for pdo in self._tpdo:
                if not pdo.valid or not pdo.objects:
                    continue
                pdo.countdown -= 1
                if pdo.countdown > 0:
                    continue
                pdo.countdown = pdo.trans_type
                if vals is None:
                    vals = core.sample_values()
                out.append(can.Message(arbitration_id=pdo.cob_id, is_extended_id=False,
                                       data=pdo.struct.pack(*[vals[o] for o in pdo.objects])))
            if out:
                self._send_all(out)
                self.stats["tpdo"] += len(out)

    def _on_nmt(self, data: bytearray) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        old = self._nmt
        if cmd == L.NMT_START:
            new = L.HB_OPERATIONAL
        elif cmd == L.NMT_STOP:
            new = L.HB_STOPPED
        elif cmd == L.NMT_PRE_OPERATIONAL:
            new = L.HB_PRE_OPERATIONAL
        elif cmd in (L.NMT_RESET_NODE, L.NMT_RESET_COMMUNICATION):
            if old == L.HB_OPERATIONAL and self._core.sm.state is State.OPERATION_ENABLED:
                self._core.fault(L.EC_COMMUNICATION)
            if cmd == L.NMT_RESET_NODE:
                self._core.reset_application()
            self._nmt = L.HB_BOOTUP
            self._send(self._cob_hb, L.heartbeat_payload(L.HB_BOOTUP))
            self._nmt = L.HB_PRE_OPERATIONAL
            return
        else:
            return
        self._nmt = new  # first: no EMCY once STOPPED
        if (old == L.HB_OPERATIONAL and new != old
                and self._core.sm.state is State.OPERATION_ENABLED):
            self._core.fault(L.EC_COMMUNICATION)
        if new == L.HB_OPERATIONAL and old != new:
            for pdo in self._tpdo:
                pdo.countdown = pdo.trans_type
        log.debug("node %d: NMT %s -> %s", self.node_id, L.NMT_STATE_NAMES.get(old),
                  L.NMT_STATE_NAMES.get(new))

    @property
    def _overload_ms(self) -> int:
        """0x2002 [ms] (0 = off), kept by the drive core."""
        return self._core.overload_ms

    # -- drive (the logic is VirtualDriveCore's) ----------------------------------------------
    def _send_emcy(self, code: int, register: int) -> None:
        if self._nmt in (L.HB_PRE_OPERATIONAL, L.HB_OPERATIONAL):
            self._send(self._cob_emcy, L.pack_emcy(code, register))
            self.stats["emcy"] += 1

    # -- heartbeat and SYNC watchdog ----------------------------------------------------------
    def _sync_timeout_s(self) -> float:
        """0 when the watchdog is off."""
        if self._sync_lost_periods <= 0:
            return 0.0
        period = self._cycle_us / 1e6 if self._cycle_us > 0 else self.sample_time_s
        return max(self._sync_lost_periods * period, self.sync_lost_min_s)

    def _timer_loop(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            hb_s = self._hb_ms / 1000.0
            if hb_s > 0 and now >= next_hb:
                if self._heartbeat_on:
                    self._send(self._cob_hb, L.heartbeat_payload(self._nmt))
                next_hb = next_hb + hb_s if next_hb + hb_s > now else now + hb_s
            elif hb_s <= 0:
                next_hb = now + 0.02
            with self._lock:
                t_out = self._sync_timeout_s()
                core = self._core
                if (t_out > 0 and core.sm.state is State.OPERATION_ENABLED
                        and self._nmt == L.HB_OPERATIONAL
                        and core.sync_silence_s(now) > t_out):
                    log.warning("node %d: no SYNC for %.3f s", self.node_id,
                                core.sync_silence_s(now))
                    core.fault(L.EC_SYNC_LOST)
            wait = min(next_hb - time.monotonic(), 0.02)
            self._stop.wait(max(wait, 0.0005))

    # -- SDO server callbacks (called under self._lock from the reader thread) ----------------
    def _pdo_from_od(self, od, com_index: int, map_index: int, number: int) -> _Pdo:
        com, mp = od[com_index], od[map_index]
        entries = [int(mp[i].default or 0) if i in mp else 0 for i in range(1, 9)]
        return _Pdo(number, int(com[1].default), int(com[2].default), int(mp[0].default), entries)

    def _rebuild_rpdo(self) -> None:
        table = {}
        for pdo in self._rpdo:
            if pdo.valid and pdo.objects:
                table[pdo.cob_id] = (pdo.struct, [self._rpdo_setters[o] for o in pdo.objects])
        self._rpdo_by_cob = table
        if self._filter_bus:
            ids = {self._cob_sync, self._cob_nmt, self._cob_sdo, *table}
            self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                  for i in sorted(ids)])

    def _pdo_of(self, index: int) -> tuple[_Pdo, bool] | None:
        for base, lst in ((0x1400, self._rpdo), (0x1600, self._rpdo),
                          (0x1800, self._tpdo), (0x1A00, self._tpdo)):
            if base <= index < base + len(lst):
                return lst[index - base], base in (0x1600, 0x1A00)
        return None

    def _on_sdo_read(self, index: int, subindex: int, od, **_: object):
        core = self._core
        if index == 0x6041:
            return core.sm.statusword
        if index == 0x603F:
            return core.sm.error_code
        if index == 0x1001:
            return core.error_register()
        if index in (0x6064, 0x6077, 0x606C, 0x2001, 0x6040, 0x6060, 0x6071, 0x60B2, 0x6072):
            return core.sample_values()[(index, 0)]
        if index == 0x6061:
            return core.mode
        if index == 0x6076:
            return core.rated_force_mN()
        if index == 0x1006:
            return self._cycle_us
        if index == 0x1017:
            return self._hb_ms
        if index == 0x2002:
            return core.overload_ms
        if index == 0x2003:
            return self._sync_lost_periods
        found = self._pdo_of(index)
        if found is not None:
            pdo, is_map = found
            if is_map:
                return pdo.count if subindex == 0 else pdo.entries[subindex - 1]
            if subindex == 1:
                return pdo.cob_raw
            if subindex == 2:
                return pdo.trans_type
        return None

    def _on_sdo_write(self, index: int, subindex: int, od, data: bytes, **_: object) -> None:
        value = od.decode_raw(data)
        core = self._core
        if index == 0x6040:
            core.apply_controlword(value)
        elif index == 0x6060:
            if value not in (Mode.NO_MODE, Mode.CST):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            core.mode = value
        elif index == 0x6071:
            core.target = value
        elif index == 0x60B2:
            core.offset = value
        elif index == 0x6072:
            core.max_torque = value
        elif index == 0x1005:
            if value & 0x7FF != L.COB_SYNC or value & 0x40000000:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # SYNC consumer on 0x080 only
        elif index == 0x1006:
            cycle_us = core.period_us(value)
            if cycle_us is None:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the plant's period is fixed
            self._cycle_us = cycle_us
        elif index == 0x1017:
            self._hb_ms = value
        elif index == 0x2002:
            core.overload_ms = value
        elif index == 0x2003:
            self._sync_lost_periods = value
        else:
            found = self._pdo_of(index)
            if found is not None:
                self._write_pdo_param(found[0], found[1], index, subindex, value)

    def _write_pdo_param(self, pdo: _Pdo, is_map: bool, index: int, sub: int, value: int) -> None:
        is_rpdo = index < 0x1800
        if is_map:
            if pdo.valid:
                raise SdoAbortedError(ABORT_DEVICE_STATE)  # invalidate the PDO first
            if sub == 0:
                if value > 8:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                try:
                    L.compile_map(pdo.entries[:value])
                except ValueError as exc:
                    raise SdoAbortedError(ABORT_PDO_LENGTH if "exceeds" in str(exc)
                                          else ABORT_NOT_MAPPABLE) from None
                if is_rpdo and not all(o in self._rpdo_setters for o in
                                       L.compile_map(pdo.entries[:value])[1]):
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)
                pdo.count = value
                pdo.compile()
            else:
                if pdo.count != 0:
                    raise SdoAbortedError(ABORT_DEVICE_STATE)  # write sub 0 = 0 first
                if value:
                    try:
                        L.compile_map([value])
                    except ValueError:
                        raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
                pdo.entries[sub - 1] = value
        elif sub == 1:
            new_valid = not value & L.COB_ID_INVALID
            if value & 0x1FFFF800 or value & 0x20000000:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # 11-bit ids only
            if pdo.valid and new_valid and value & 0x7FF != pdo.cob_id:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # change the id only while invalid
            pdo.cob_raw = value
            if new_valid:
                pdo.countdown = pdo.trans_type
        elif sub == 2:
            ok = (0 <= value <= 240 or value >= 254) if is_rpdo else 1 <= value <= 240
            if not ok:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            pdo.trans_type = value
            pdo.countdown = max(value, 1)
        if is_rpdo:
            self._rebuild_rpdo()


# -- stand-alone servo ----------------------------------------------------------------------
def run_servo(bus: can.BusABC, node_id: int, plant, sample_time_s: float, rated_force_N: float,
              counts_per_m: float, *, heartbeat_period_s: float = 0.1, where: str = "",
              stop_event: threading.Event | None = None, ready_callback=None, out=None) -> int:
    """Run a :class:`VirtualServoNode` on ``bus`` (the caller owns it) until ``stop_event`` is
    set (or SIGINT/SIGTERM when called from the main thread without one).

    Prints one ready line naming ``where`` (default: the bus's channel info) to ``out`` (default
    stdout) and calls ``ready_callback(node)``. Returns 0 when stopped, 3 when the bus went away
    (a failed send, a receive error, the hub closed the connection: one line on stderr).
    """
    spec = ServoSpec(bus, node_id, plant, sample_time_s, rated_force_N, counts_per_m,
                     heartbeat_period_s, where)
    return run_servos([spec], stop_event=stop_event, out=out,
                      ready_callback=None if ready_callback is None
                      else lambda nodes: ready_callback(nodes[0]))


class ServoSpec(NamedTuple):
    """One node of :func:`run_servos`: its bus (the caller owns it), the
    :class:`VirtualServoNode` arguments, and ``where`` for the ready line."""

    bus: can.BusABC
    node_id: int
    plant: Any
    sample_time_s: float
    rated_force_N: float
    counts_per_m: float
    heartbeat_period_s: float = 0.1
    where: str = ""


def run_servos(specs: list[ServoSpec], *, stop_event: threading.Event | None = None,
               ready_callback=None, out=None) -> int:
    """Run one :class:`VirtualServoNode` per spec (several nodes of one process, e.g. the two
    axes of a bilateral set-up on one bus) until ``stop_event`` is set (or SIGINT/SIGTERM from
    the main thread without one).

    Every node is up before the first ready line (one per node, ``servo node N ready on
    WHERE ...``); then ``ready_callback(nodes)``. Returns 0 when stopped, 3 when any node's bus
    went away (one line on stderr; all nodes are closed).
    """
    ids = [s.node_id for s in specs]
    if len(set(ids)) != len(ids):
        raise ValueError(f"node ids {ids}: each node of one servo process needs its own id")
    nodes: list[VirtualServoNode] = []
    try:
        with stop_on_signals(stop_event) as stop:
            for s in specs:
                nodes.append(VirtualServoNode(s.bus, s.node_id, s.plant, s.sample_time_s,
                                              s.rated_force_N, s.counts_per_m,
                                              heartbeat_period_s=s.heartbeat_period_s))
            for s in specs:
                print(f"servo node {s.node_id} ready on {s.where or s.bus.channel_info} "
                      f"(Ts {s.sample_time_s * 1e3:g} ms, rated {s.rated_force_N:g} N)",
                      file=out or sys.stdout, flush=True)
            if ready_callback is not None:
                ready_callback(nodes)
            while not stop.wait(0.2):
                for s, node in zip(specs, nodes):
                    why = node.bus_lost()
                    if why is not None:
                        print(f"servo node {s.node_id}: bus {s.where or s.bus.channel_info} "
                              f"lost ({why}); stopping", file=sys.stderr, flush=True)
                        return 3
    finally:
        for node in nodes:
            node.close()
    return 0


__all__ = ["EDS_PATH", "ServoSpec", "VirtualServoNode", "run_servo", "run_servos"]
