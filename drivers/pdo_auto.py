"""PDO auto-mapping (``drive.pdo: auto``): the mapping a CST session needs, written by SDO with
the CiA 301 procedure, and the drive's own mapping put back on exit (``drive.restore_pdo``).

The layout written (node id ``n``, each PDO at most 64 bits, transmission type 1):

* RPDO1: controlword 0x6040, target torque 0x6071, torque offset 0x60B2 (where the drive has it);
* TPDO1: statusword 0x6041, position actual 0x6064, torque actual 0x6077;
* TPDO2: velocity actual 0x606C, error code 0x603F, mode display 0x6061, and on the virtual
  servo the SYNC-counter echo 0x2004;
* TPDO3: the contact force 0x2001 on the virtual servo (its manufacturer objects, known by its
  vendor id: on another drive 0x2001 and 0x2004 mean something else and are not mapped);
* any other valid TPDO is invalidated (the master waits for every valid TPDO each cycle).

Per PDO, in this order: COB-ID with bit 31 set (invalid), mapping sub 0 = 0, the entries
sub 1..n, sub 0 = n, the COB-ID valid, transmission type 1. Every SDO answer is checked by the
transport's ``write`` (a refusal is a DriveError naming the object, the value and the step).
The COB-ID kept is the drive's own 11-bit id (where it has none, the predefined one: RPDO1
0x200 + node id, TPDO1 0x180 + node id, ...).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from drivers.protocol.cia301 import (
    COB_ID_INVALID,
    COB_RPDO,
    COB_TPDO,
    OBJECTS,
    entry_for,
    split_entry,
)

#: vendor id (0x1018:1) of the virtual servo ("SMHT"): its manufacturer objects 0x2001/0x2004
VIRTUAL_SERVO_VENDOR_ID = 0x534D4854
U8, U32 = "<B", "<I"

Read = Callable[..., "int | None"]  # (index, sub, fmt, missing_ok=...) -> value | None
Write = Callable[..., None]  # (index, sub, fmt, value, why) -> None, DriveError when refused


@dataclass(frozen=True)
class PdoParams:
    """One PDO's parameters as the drive had them: kind 'RPDO'/'TPDO', number 1..4, raw COB-ID
    (bit 31 included), transmission type (None: unreadable), mapping entries."""

    kind: str
    number: int
    cob_raw: int
    trans_type: int | None
    entries: tuple[int, ...]

    @property
    def com(self) -> int:
        return (0x1400 if self.kind == "RPDO" else 0x1800) + self.number - 1

    @property
    def mapping(self) -> int:
        return self.com + 0x200

    @property
    def valid(self) -> bool:
        return not self.cob_raw & COB_ID_INVALID

    @property
    def objects(self) -> tuple[tuple[int, int], ...]:
        """The mapped objects as (index, subindex)."""
        return tuple(split_entry(e)[:2] for e in self.entries)

    def describe(self) -> str:
        state = "valid" if self.valid else "invalid"
        objs = ", ".join(f"0x{i:04X}" + (f":{s}" if s else "") for i, s in self.objects)
        return (f"{self.kind}{self.number} COB-ID 0x{self.cob_raw & 0x7FF:03X} {state}, "
                f"transmission type {self.trans_type}, maps [{objs}]")


def read_pdos(read: Read, kind: str) -> list[PdoParams]:
    """The drive's RPDOs or TPDOs (those it has, 1..4) as they are now."""
    out = []
    com0 = 0x1400 if kind == "RPDO" else 0x1800
    for i in range(4):
        cob = read(com0 + i, 1, U32, missing_ok=True)
        if cob is None:
            break
        tt = read(com0 + i, 2, U8, missing_ok=True)
        n = read(com0 + 0x200 + i, 0, U8, missing_ok=True) or 0
        entries = tuple(int(read(com0 + 0x200 + i, s, U32) or 0) for s in range(1, int(n) + 1))
        out.append(PdoParams(kind, i + 1, int(cob), None if tt is None else int(tt), entries))
    return out


def session_layout(read: Read, vendor_id: int | None) -> dict[str, dict[int, tuple[int, ...]]]:
    """{'RPDO': {1: entries}, 'TPDO': {1: ..., 2: ..., 3: ...}} for this drive."""
    def has(index: int) -> bool:
        return read(index, 0, "<" + OBJECTS[(index, 0)][0], missing_ok=True) is not None

    virtual = vendor_id == VIRTUAL_SERVO_VENDOR_ID
    rpdo = [entry_for(0x6040), entry_for(0x6071)]
    if has(0x60B2):
        rpdo.append(entry_for(0x60B2))
    tpdo2 = [entry_for(0x606C), entry_for(0x603F), entry_for(0x6061)]
    if virtual and has(0x2004):
        tpdo2.append(entry_for(0x2004))
    tpdo: dict[int, tuple[int, ...]] = {
        1: (entry_for(0x6041), entry_for(0x6064), entry_for(0x6077)), 2: tuple(tpdo2)}
    if virtual and has(0x2001):
        tpdo[3] = (entry_for(0x2001),)
    return {"RPDO": {1: tuple(rpdo)}, "TPDO": tpdo}


def _name(entry: int) -> str:
    index, sub, _ = split_entry(entry)
    info = OBJECTS.get((index, sub))
    return f"0x{index:04X}" + (f" {info[2]}" if info else "")


def write_mapping(write: Write, pdo: PdoParams, cob_raw: int, entries: tuple[int, ...],
                  trans_type: int | None = 1) -> None:
    """The CiA 301 sequence for one PDO: invalidate, count 0, entries, count, COB-ID
    ``cob_raw`` (bit 31 as given), transmission type (None: left as is)."""
    what = f"{pdo.kind}{pdo.number}"
    com, mp = pdo.com, pdo.mapping
    write(com, 1, U32, (cob_raw | COB_ID_INVALID) & 0xFFFFFFFF,
          f" ({what} COB-ID invalid, before remapping)")
    write(mp, 0, U8, 0, f" ({what} mapping count 0)")
    for k, e in enumerate(entries, 1):
        write(mp, k, U32, e, f" ({what} mapping entry {k}: {_name(e)})")
    write(mp, 0, U8, len(entries), f" ({what} mapping count {len(entries)})")
    if not cob_raw & COB_ID_INVALID:
        write(com, 1, U32, cob_raw, f" ({what} COB-ID valid)")
    if trans_type is not None:
        write(com, 2, U8, trans_type, f" ({what} transmission type {trans_type})")


def _cob_for(pdo: PdoParams, node_id: int) -> int:
    """The drive's COB-ID (bits 0..30), valid; the predefined one where the drive has none."""
    cob = pdo.cob_raw & ~COB_ID_INVALID & 0xFFFFFFFF
    if cob & 0x7FF == 0:
        base = COB_RPDO if pdo.kind == "RPDO" else COB_TPDO
        cob |= base[pdo.number - 1] + node_id
    return cob


def auto_map(read: Read, write: Write, node_id: int, vendor_id: int | None,
             originals: list[PdoParams] | None = None) -> list[PdoParams]:
    """Write the session's mapping; returns the original parameters of every PDO written
    (for :func:`restore`). Every PDO is read, and a drive without RPDO1 or TPDO1/TPDO2
    refused (ValueError), before the first write; ``originals``, where given, holds the
    PDOs to be written before the first write, so that a failure or an interrupt inside the
    remap can be undone."""
    layout = session_layout(read, vendor_id)
    plan: list[tuple[PdoParams, tuple[int, ...] | None]] = []  # entries None: invalidate
    for kind in ("RPDO", "TPDO"):
        have = {p.number: p for p in read_pdos(read, kind)}
        want = layout[kind]
        lacking = [n for n in want if n not in have and (kind, n) != ("TPDO", 3)]
        if lacking:
            raise ValueError(f"the drive has no {kind}{lacking[0]} (0x"
                             f"{(0x1400 if kind == 'RPDO' else 0x1800) + lacking[0] - 1:04X})")
        for number, pdo in have.items():
            if want.get(number) is not None or (kind == "TPDO" and pdo.valid):
                plan.append((pdo, want.get(number)))
    if originals is None:
        originals = []
    originals.extend(pdo for pdo, _ in plan)
    for pdo, entries in plan:
        if entries is not None:
            write_mapping(write, pdo, _cob_for(pdo, node_id), entries)
        else:
            write(pdo.com, 1, U32, pdo.cob_raw | COB_ID_INVALID,
                  f" (TPDO{pdo.number} COB-ID invalid: not used by the session)")
    return originals


def restore(write: Write, originals: list[PdoParams]) -> None:
    """Put the PDOs back as :func:`auto_map` found them."""
    for pdo in originals:
        write_mapping(write, pdo, pdo.cob_raw, pdo.entries, pdo.trans_type)


__all__ = ["PdoParams", "VIRTUAL_SERVO_VENDOR_ID", "auto_map", "read_pdos", "restore",
           "session_layout", "write_mapping"]
