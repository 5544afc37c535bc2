"""``drive.pdo: auto``: the exact CiA 301 SDO sequence the master writes (a scripted drive, as in
test_canopen_bytes.py: the harness of _can_trace.py), the restore on exit, refusals named by
object, the virtual servo refusing what a real node refuses, and a session against a node that
starts with another mapping."""
from __future__ import annotations

import dataclasses

import pytest
from _can_trace import U8, U32, default_table, frames, make_cfg, node_peers, scripted_drives

import virtual_servo.inprocess as inprocess
from drivers.protocol.cia301 import entry_for
from drivers.protocol.drive import DriveError
from hil.config import load_config
from hil.scenarios import resolve
from hil.session import Session, open_drive
from virtual_servo.canopen_node import VirtualServoNode

I32 = "<i"

#: the session's mapping on node 1 (the scripted drive is a virtual servo by its vendor id)
AUTO_TRACE = """
601 23 00 14 01 01 02 00 80   # RPDO1 COB-ID 0x201 invalid
601 2F 00 16 00 00 00 00 00   # count 0
601 23 00 16 01 10 00 40 60   # controlword
601 23 00 16 02 10 00 71 60   # target torque
601 23 00 16 03 10 00 B2 60   # torque offset
601 2F 00 16 00 03 00 00 00   # count 3
601 23 00 14 01 01 02 00 00   # COB-ID valid
601 2F 00 14 02 01 00 00 00   # transmission type 1
601 23 00 18 01 81 01 00 80   # TPDO1
601 2F 00 1A 00 00 00 00 00
601 23 00 1A 01 10 00 41 60   # statusword
601 23 00 1A 02 20 00 64 60   # position
601 23 00 1A 03 10 00 77 60   # torque
601 2F 00 1A 00 03 00 00 00
601 23 00 18 01 81 01 00 00
601 2F 00 18 02 01 00 00 00
601 23 01 18 01 81 02 00 80   # TPDO2
601 2F 01 1A 00 00 00 00 00
601 23 01 1A 01 20 00 6C 60   # velocity
601 23 01 1A 02 10 00 3F 60   # error code
601 23 01 1A 03 08 00 61 60   # mode display
601 23 01 1A 04 08 00 04 20   # SYNC-counter echo
601 2F 01 1A 00 04 00 00 00
601 23 01 18 01 81 02 00 00
601 2F 01 18 02 01 00 00 00
601 23 02 18 01 81 03 00 80   # TPDO3
601 2F 02 1A 00 00 00 00 00
601 23 02 1A 01 20 00 01 20   # contact force
601 2F 02 1A 00 01 00 00 00
601 23 02 18 01 81 03 00 00
601 2F 02 18 02 01 00 00 00
"""                           # TPDO4 is invalid already: not written

#: restore_pdo on close: NMT pre-operational, then each PDO back as it was
RESTORE_TRACE = """
000 80 01
601 23 00 14 01 01 02 00 80
601 2F 00 16 00 00 00 00 00
601 23 00 16 01 10 00 40 60
601 23 00 16 02 10 00 71 60
601 23 00 16 03 10 00 B2 60
601 2F 00 16 00 03 00 00 00
601 23 00 14 01 01 02 00 00
601 2F 00 14 02 01 00 00 00
601 23 00 18 01 81 01 00 80
601 2F 00 1A 00 00 00 00 00
601 23 00 1A 01 10 00 41 60
601 23 00 1A 02 20 00 64 60
601 23 00 1A 03 10 00 77 60
601 2F 00 1A 00 03 00 00 00
601 23 00 18 01 81 01 00 00
601 2F 00 18 02 01 00 00 00
601 23 01 18 01 81 02 00 80
601 2F 01 1A 00 00 00 00 00
601 23 01 1A 01 20 00 6C 60
601 23 01 1A 02 10 00 3F 60
601 23 01 1A 03 08 00 61 60
601 2F 01 1A 00 03 00 00 00   # the drive had 3 entries
601 23 01 18 01 81 02 00 00
601 2F 01 18 02 FE 00 00 00   # and transmission type 254
601 23 02 18 01 81 03 00 80
601 2F 02 1A 00 00 00 00 00
601 23 02 1A 01 20 00 01 20
601 2F 02 1A 00 01 00 00 00
601 23 02 18 01 81 03 00 00
601 2F 02 18 02 01 00 00 00
"""


def pdo_keys(table: dict) -> dict:
    return {k: v for k, v in table.items() if 0x1400 <= k[0] < 0x1C00}


def remap_table() -> dict:
    t = default_table()
    t[(0x1A01, 4)] = (U32, 0)
    t[(0x2004, 0)] = (U8, 0)
    t[(0x2001, 0)] = (I32, 0)
    return t


def pdo_writes(sent) -> list:
    """The SDO downloads to PDO parameters (0x1400..0x1BFF) and NMT commands, in order."""
    return [(c, d) for c, d in sent
            if c == 0x000 or (c == 0x601 and d[0] & 0xE0 == 0x20 and 0x14 <= d[2] < 0x1C)]


@pytest.fixture
def scripted():
    with scripted_drives() as make:
        yield lambda table, **drive: make(make_cfg(**drive), table)


def test_auto_mapping_sdo_sequence_and_restore(scripted):
    table = remap_table()
    before = dict(pdo_keys(table))
    drv, bus = scripted(table, pdo="auto", restore_pdo=True)
    drv.open()
    writes = pdo_writes(bus.sent)
    assert writes[0] == (0x000, b"\x80\x01")  # pre-operational before any remapping
    assert writes[1:-1] == frames(AUTO_TRACE)
    assert writes[-1] == (0x000, b"\x01\x01")  # NMT start after the set-up
    # the master read the new mapping back and decodes it
    assert drv.rpdo.entries == (0x60400010, 0x60710010, 0x60B20010)
    assert [p.entries for p in drv.tpdos][1] == (0x606C0020, 0x603F0010, 0x60610008, 0x20040008)
    del bus.sent[:]
    drv.close()
    assert pdo_writes(bus.sent) == frames(RESTORE_TRACE)
    after = pdo_keys(table)
    assert after.pop((0x1A01, 4)) == (U32, entry_for(0x2004))  # beyond the count 3: unused
    before.pop((0x1A01, 4))
    assert after == before


def test_keep_writes_no_mapping(scripted):
    drv, bus = scripted(remap_table())
    drv.open()
    assert [d[:3] for _, d in pdo_writes(bus.sent)[1:-1]] == [b"\x2F\x01\x18"]  # only a tt
    drv.close()


def test_auto_without_restore_leaves_the_new_mapping(scripted):
    table = remap_table()
    drv, bus = scripted(table, pdo="auto")
    drv.open()
    del bus.sent[:]
    drv.close()
    assert pdo_writes(bus.sent) == []
    assert table[(0x1A01, 0)] == (U8, 4)


def test_a_refused_entry_names_the_object(scripted):
    table = remap_table()
    del table[(0x1A01, 4)]  # the drive has only 3 entries in TPDO2: the 4th write is refused
    drv, _ = scripted(table, pdo="auto", restore_pdo=True)
    with pytest.raises(DriveError) as err:
        drv.open()
    msg = str(err.value)
    assert "writing 0x1A01:04 = 537133064 refused" in msg
    assert "TPDO2 mapping entry 4: 0x2004 SYNC counter echo" in msg
    # the PDOs already written were put back on the way out
    assert table[(0x1400, 1)] == (U32, 0x201) and table[(0x1A00, 0)] == (U8, 3)


def _tpdo1_status_and_position(table: dict) -> dict:
    """TPDO1 mapping statusword + position only (count 2, sub 3 unused)."""
    table[(0x1A00, 0)] = (U8, 2)
    table[(0x1A00, 3)] = (U32, 0)
    return dict(pdo_keys(table))


def _failing_at(bus, head: bytes, exc: BaseException | None):
    """Make the scripted drive refuse (``exc`` None: an SDO abort) or interrupt (raise ``exc``
    once, no answer: SIGINT mid-remap) the first download to ``head`` (index, sub)."""
    real = bus._sdo
    fired = []

    def hook(req):
        if req[0] & 0xE0 == 0x20 and req[1:4] == head and not fired:
            fired.append(req)
            if exc is not None:
                raise exc
            bus.put(0x581, b"\x80" + req[1:4] + b"\x41\x00\x04\x06")
            return
        real(req)

    bus._sdo = hook
    return fired


@pytest.mark.parametrize("exc", [None, KeyboardInterrupt()], ids=["refused", "sigint"])
def test_a_failure_inside_the_remap_restores_the_drives_mapping(scripted, exc):
    """E6: restore_pdo covers a set-up that fails inside the remap (a refused 0x1A00:03, or
    SIGINT there): TPDO1 is the drive's statusword + position again, valid (it was left
    invalid and empty: the originals were recorded only after auto_map returned)."""
    table = remap_table()
    before = _tpdo1_status_and_position(table)
    drv, bus = scripted(table, pdo="auto", restore_pdo=True)
    fired = _failing_at(bus, b"\x00\x1A\x03", exc)
    with pytest.raises(DriveError if exc is None else KeyboardInterrupt):
        drv.open()
    assert fired
    after = pdo_keys(table)
    for key in [(0x1A00, 3), (0x1A01, 4)]:  # beyond the count: what was written may stay
        after.pop(key, None)
        before.pop(key, None)
    assert after == before
    assert table[(0x1800, 1)] == (U32, 0x181)  # TPDO1 valid


def test_a_drive_lacking_a_tpdo_after_the_rpdo_was_written_is_restored(scripted):
    """A drive without TPDO2 is refused before any PDO is written (the RPDO was remapped
    first, then left so)."""
    table = remap_table()
    for key in [k for k in table if k[0] in (0x1801, 0x1A01)]:
        del table[key]
    table[(0x1600, 0)] = (U8, 2)  # the drive's RPDO1: controlword + target torque
    table[(0x1600, 3)] = (U32, 0)
    before = dict(pdo_keys(table))
    drv, bus = scripted(table, pdo="auto", restore_pdo=True)
    with pytest.raises(DriveError, match="no TPDO2"):
        drv.open()
    assert pdo_keys(table) == before


# -- the virtual servo node refuses what a real node refuses ----------------------------------
@pytest.fixture
def node_peer():
    from virtual_servo._plant import Plant

    with node_peers(lambda: Plant(0.001, 1.0)) as make:
        yield make


def test_node_refuses_non_mappable_and_too_long(node_peer):
    _, peer = node_peer()
    peer.send("601 23 00 18 01 81 01 00 80\n601 2F 00 1A 00 00 00 00 00")
    peer.expect("581 60 00 18 01 00 00 00 00\n581 60 00 1A 00 00 00 00 00")
    peer.send("601 23 00 1A 01 20 00 76 60")  # rated torque 0x6076: not mappable
    peer.expect("581 80 00 1A 01 41 00 04 06")
    peer.send("""
    601 23 00 1A 01 20 00 64 60
    601 23 00 1A 02 20 00 6C 60
    601 23 00 1A 03 10 00 41 60
    601 2F 00 1A 00 03 00 00 00
    """)  # 80 bits in one PDO
    peer.expect("""
    581 60 00 1A 01 00 00 00 00
    581 60 00 1A 02 00 00 00 00
    581 60 00 1A 03 00 00 00 00
    581 80 00 1A 00 42 00 04 06
    """)
    peer.send("601 23 00 14 01 01 02 00 80\n601 2F 00 16 00 00 00 00 00\n"
              "601 23 00 16 01 10 00 41 60\n601 2F 00 16 00 01 00 00 00")  # RPDO <- statusword
    peer.expect("581 60 00 14 01 00 00 00 00\n581 60 00 16 00 00 00 00 00\n"
                "581 60 00 16 01 00 00 00 00\n581 80 00 16 00 41 00 04 06")


def test_node_refusal_is_named_by_the_master(scripted):
    table = remap_table()
    table[(0x1A00, 3)] = (U32, 0)
    drv, bus = scripted(table, pdo="auto")

    def refuse(req, real=bus._sdo):  # the drive refuses 0x6077 in TPDO1, as not mappable
        if req[0] & 0xE0 == 0x20 and req[1:4] == b"\x00\x1A\x03" and req[7] == 0x60 \
                and req[6] == 0x77:
            bus.put(0x581, b"\x80" + req[1:4] + b"\x41\x00\x04\x06")
            return
        real(req)

    bus._sdo = refuse
    with pytest.raises(DriveError, match=r"0x1A00:03 = \d+ refused: 0x06040041 .*TPDO1 mapping "
                                         r"entry 3: 0x6077 torque actual"):
        drv.open()


# -- end to end: a session against a node with another default mapping -------------------------
#: RPDO1 carries the controlword only, TPDO1 lacks the statusword, TPDO2 is off
OTHER_MAPPING = {
    (0x1600, 0): 1, (0x1600, 2): 0, (0x1600, 3): 0,
    (0x1A00, 0): 2, (0x1A00, 1): entry_for(0x6064), (0x1A00, 2): entry_for(0x6077),
    (0x1A00, 3): 0, (0x1801, 1): 0x80000285,
}


def session_cfg(request, **drive):
    base = load_config(resolve("thesis2-smith-right-delay"), ["duration_s=0.5"])
    sets = [f"drive.bus.channel=auto-{request.node.name}"] + [f"drive.{k}={v}"
                                                              for k, v in drive.items()]
    d = load_config("configs/drives/virtual-servo-inprocess.yaml", sets)
    return dataclasses.replace(base, drive=d.drive, plant=d.plant)


@pytest.fixture
def other_node(monkeypatch):
    nodes = []

    def make(*a, **kw):
        node = VirtualServoNode(*a, od_defaults=OTHER_MAPPING, **kw)
        nodes.append(node)
        return node

    monkeypatch.setattr(inprocess, "VirtualServoNode", make)
    return nodes


def test_keep_refuses_the_other_mapping(request, other_node):
    drive = open_drive(session_cfg(request))
    with pytest.raises(DriveError, match=r"drive\.pdo: auto writes the mapping"):
        drive.open()
    drive.close()


def test_session_after_auto_mapping_and_restore(request, other_node):
    res = Session(session_cfg(request, pdo="auto", restore_pdo="true")).run()
    assert res.outcome == "completed", res.stop_reason
    assert abs(res.columns["x"][-1] - res.columns["x_ref"][-1]) < 0.002
    node = other_node[0]
    assert node._rpdo[0].entries[:node._rpdo[0].count] == [entry_for(0x6040)]
    assert node._tpdo[0].entries[:2] == [entry_for(0x6064), entry_for(0x6077)]
    assert node._tpdo[1].cob_raw == 0x80000285
