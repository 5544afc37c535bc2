"""CiA 301 as both ends of the CST drive's bus use it: COB-IDs, NMT and heartbeat, EMCY and SDO
abort codes with their texts, the error register, and the PDO layout (mapping entries compiled to
:class:`struct.Struct`). The default layout is in ``docs/canopen.md``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

# -- COB-IDs (11-bit, predefined connection set) -------------------------------------------
COB_NMT = 0x000
COB_SYNC = 0x080
COB_EMCY = 0x080  # + node id
COB_TPDO = (0x180, 0x280, 0x380, 0x480)  # + node id
COB_RPDO = (0x200, 0x300, 0x400, 0x500)  # + node id
COB_SDO_TX = 0x580  # server -> client, + node id
COB_SDO_RX = 0x600  # client -> server, + node id
COB_HEARTBEAT = 0x700  # + node id

COB_ID_INVALID = 0x80000000  # PDO COB-ID bit 31: PDO does not exist / is not valid
COB_ID_NO_RTR = 0x40000000  # bit 30: no RTR allowed on this PDO

# -- NMT -------------------------------------------------------------------------------
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT states as a heartbeat reports them (the serial HEARTBEAT uses the same values)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


HB_BOOTUP = NmtState.BOOT_UP
HB_STOPPED = NmtState.STOPPED
HB_OPERATIONAL = NmtState.OPERATIONAL
HB_PRE_OPERATIONAL = NmtState.PRE_OPERATIONAL
NMT_STATE_NAMES: dict[int, str] = {HB_BOOTUP: "BOOT-UP", HB_STOPPED: "STOPPED", HB_OPERATIONAL: "OPERATIONAL",
                   HB_PRE_OPERATIONAL: "PRE-OPERATIONAL"}


def nmt_state_name(state: int) -> str:
    """``OPERATIONAL``, ``PRE-OPERATIONAL``, ... or the hex value of an unknown state."""
    return NMT_STATE_NAMES.get(state, f"0x{state:02X}")


def heartbeat_payload(nmt_state: int) -> bytes:
    """The one data byte of a heartbeat (0x700+id) frame."""
    return bytes((nmt_state & 0x7F,))


#: the SYNC counter (CiA 301 0x1019) runs 1..this, then wraps to 1
SYNC_COUNTER_MAX = 240


def next_sync_counter(count: int, steps: int = 1) -> int:
    """The SYNC counter ``steps`` SYNCs after ``count`` (1..240, wrapping to 1)."""
    return (count + steps - 1) % SYNC_COUNTER_MAX + 1


def sync_counter_steps(last: int, counter: int) -> int:
    """SYNCs from the one that carried ``last`` to the one carrying ``counter`` (1..240): more
    than 1 when the master skipped some."""
    return (counter - last) % SYNC_COUNTER_MAX or SYNC_COUNTER_MAX


# -- mappable objects --------------------------------------------------------------------
#: (index, subindex) -> (struct format, bits, name [unit])
OBJECTS: dict[tuple[int, int], tuple[str, int, str]] = {
    (0x6040, 0): ("H", 16, "controlword"),
    (0x6041, 0): ("H", 16, "statusword"),
    (0x6060, 0): ("b", 8, "modes of operation"),
    (0x6061, 0): ("b", 8, "modes of operation display"),
    (0x6064, 0): ("i", 32, "position actual value [counts]"),
    (0x606C, 0): ("i", 32, "velocity actual value [counts/s]"),
    (0x6071, 0): ("h", 16, "target torque [per mille of rated]"),
    (0x6072, 0): ("H", 16, "max torque [per mille of rated]"),
    (0x6077, 0): ("h", 16, "torque actual value [per mille of rated]"),
    (0x603F, 0): ("H", 16, "error code"),
    (0x60B2, 0): ("h", 16, "torque offset [per mille of rated]"),
    (0x2001, 0): ("i", 32, "contact force [mN]"),
    (0x2004, 0): ("B", 8, "SYNC counter echo"),
}
#: manufacturer object of the virtual servo: the counter of the SYNC a TPDO was sampled at
SYNC_ECHO = (0x2004, 0)

#: CiA 301 dummy objects (index -> bits) usable as padding in a mapping
DUMMY_BITS = {0x0002: 8, 0x0003: 16, 0x0004: 32, 0x0005: 8, 0x0006: 16, 0x0007: 32}

MAX_PDO_BITS = 64


def map_entry(index: int, subindex: int, bits: int) -> int:
    """The UNSIGNED32 mapping entry for an object."""
    return (index & 0xFFFF) << 16 | (subindex & 0xFF) << 8 | (bits & 0xFF)


def split_entry(entry: int) -> tuple[int, int, int]:
    """(index, subindex, bits) of a mapping entry."""
    return entry >> 16 & 0xFFFF, entry >> 8 & 0xFF, entry & 0xFF


def entry_for(index: int, subindex: int = 0) -> int:
    """The mapping entry of a known object, its length from :data:`OBJECTS`."""
    return map_entry(index, subindex, OBJECTS[(index, subindex)][1])


def compile_map(entries: tuple[int, ...] | list[int]) -> tuple[struct.Struct, tuple[tuple[int, int], ...]]:
    """A little-endian ``Struct`` for a PDO mapping and the (index, subindex) of each value it
    packs, in order (dummy entries become pad bytes and carry no value).

    Raises ValueError for an object that cannot be mapped (unknown, wrong length, not
    byte-aligned) or a mapping longer than 64 bits.
    """
    fmt = ["<"]
    objs: list[tuple[int, int]] = []
    total = 0
    for e in entries:
        index, sub, bits = split_entry(e)
        if index in DUMMY_BITS and sub == 0:
            if bits != DUMMY_BITS[index]:
                raise ValueError(f"dummy entry 0x{e:08X}: length {bits} != {DUMMY_BITS[index]}")
            fmt.append(f"{bits // 8}x")
        else:
            info = OBJECTS.get((index, sub))
            if info is None:
                raise ValueError(f"object 0x{index:04X}:{sub:02X} cannot be mapped (entry 0x{e:08X})")
            if bits != info[1]:
                raise ValueError(f"entry 0x{e:08X}: object 0x{index:04X} has {info[1]} bits, not {bits}")
            fmt.append(info[0])
            objs.append((index, sub))
        total += bits
    if total > MAX_PDO_BITS:
        raise ValueError(f"mapping of {total} bits exceeds {MAX_PDO_BITS} bits")
    return struct.Struct("".join(fmt)), tuple(objs)


@dataclass(frozen=True)
class PdoMap:
    """One PDO: number (1-based), COB-ID (11 bits), valid, transmission type, mapping entries."""

    number: int
    cob_id: int
    enabled: bool = True
    transmission_type: int = 1
    entries: tuple[int, ...] = ()

    @property
    def objects(self) -> tuple[tuple[int, int], ...]:
        return compile_map(self.entries)[1]

    @property
    def struct(self) -> struct.Struct:
        return compile_map(self.entries)[0]


#: default mappings of the virtual servo's EDS (the layout in docs/canopen.md)
DEFAULT_RPDO: dict[int, tuple[int, ...]] = {
    1: (entry_for(0x6040), entry_for(0x6071), entry_for(0x60B2)),
}
DEFAULT_TPDO: dict[int, tuple[int, ...]] = {
    1: (entry_for(0x6041), entry_for(0x6064), entry_for(0x6077)),
    2: (entry_for(0x606C), entry_for(0x603F), entry_for(0x6061), entry_for(0x2004)),
    3: (entry_for(0x2001),),
}

# -- EMCY ---------------------------------------------------------------------------------
EMCY_STRUCT = struct.Struct("<HB5s")  # error code, error register (0x1001), manufacturer bytes

#: error register (0x1001) bits
ERR_REG_GENERIC = 0x01
ERR_REG_CURRENT = 0x02
ERR_REG_VOLTAGE = 0x04
ERR_REG_TEMPERATURE = 0x08
ERR_REG_COMMUNICATION = 0x10
ERR_REG_PROFILE = 0x20
ERR_REG_MANUFACTURER = 0x80

# error codes this project uses (CiA 301 / CiA 402)
EC_NO_ERROR = 0x0000
EC_OVERLOAD = 0x2310  # continuous over current: force at the limit for too long
EC_COMMUNICATION = 0x8100  # communication, generic: NMT left OPERATIONAL in Operation Enabled
EC_HEARTBEAT = 0x8130  # life guard / heartbeat error (serial: no SYNC on the link)
EC_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EC_FOLLOWING_ERROR = 0x8611
EC_SYNC_LOST = 0x8700  # sync controller: SYNC lost while Operation Enabled
#: manufacturer: a fault injected (tests, operator). Not 0xFF00, the first device-specific
#: code, which a real drive may use for its own generic fault
EC_FORCED = 0xFF01

#: exact meanings of the codes this project reports; others get their CiA 301 class
EMCY_MEANING: dict[int, str] = {
    EC_NO_ERROR: "error reset / no error",
    0x1000: "generic error",
    EC_OVERLOAD: "continuous over current (force limit exceeded for too long)",
    0x3210: "DC link over voltage",
    0x4310: "drive temperature",
    0x5530: "EEPROM error",
    0x6320: "parameter error",
    EC_COMMUNICATION: "communication error (NMT left OPERATIONAL while Operation Enabled)",
    0x8110: "CAN overrun",
    0x8120: "CAN in error passive mode",
    EC_HEARTBEAT: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    EC_PDO_LENGTH: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8250: "RPDO timeout",
    EC_FOLLOWING_ERROR: "following error",
    EC_SYNC_LOST: "sync controller: SYNC lost",
    EC_FORCED: "fault injected",
}

#: error register (0x1001) classes, tried in order, the first match wins: (mask, values, bit)
#: sets ``bit`` when ``code & mask in values`` (the generic bit is always set in FAULT)
ERROR_REGISTER_CLASSES: tuple[tuple[int, tuple[int, ...], int], ...] = (
    (0xF000, (0x2000,), ERR_REG_CURRENT),
    (0xFF00, (0x8100, 0x8200), ERR_REG_COMMUNICATION),
    (0xFFFF, (EC_SYNC_LOST,), ERR_REG_COMMUNICATION),
    (0xFF00, (0x8600,), ERR_REG_PROFILE),
    (0xFF00, (0xFF00,), ERR_REG_MANUFACTURER),
)


def emcy_meaning(code: int) -> str:
    """Text for an EMCY error code: the exact meaning where known, else its CiA 301 class
    (canopen's table, ``canopen.emcy.EmcyError.DESCRIPTIONS``)."""
    if code in EMCY_MEANING:
        return EMCY_MEANING[code]
    from canopen.emcy import EmcyError  # only on this (error) path: the serial side needs no can

    for value, mask, text in EmcyError.DESCRIPTIONS:
        if code & mask == value:
            return text.lower()
    return "unknown"


def emcy_text(code: int) -> str:
    """``0x2310 (continuous over current ...)``: an error code for messages."""
    return f"0x{code:04X} ({emcy_meaning(code)})"


def error_register(code: int) -> int:
    """0x1001 of a drive in FAULT with error ``code`` (0 for no code)."""
    if not code:
        return 0
    for mask, values, bit in ERROR_REGISTER_CLASSES:
        if code & mask in values:
            return ERR_REG_GENERIC | bit
    return ERR_REG_GENERIC


def pack_emcy(code: int, register: int, manufacturer: bytes = b"") -> bytes:
    """The 8 data bytes of an EMCY (0x080+id) frame."""
    return EMCY_STRUCT.pack(code & 0xFFFF, register & 0xFF, bytes(manufacturer[:5]))


def unpack_emcy(data: bytes | bytearray) -> tuple[int, int, bytes]:
    """(error code, error register, manufacturer bytes) of an EMCY payload (short ones padded)."""
    data = bytes(data)
    if len(data) < 8:
        data = data + bytes(8 - len(data))
    return EMCY_STRUCT.unpack_from(data)


# -- SDO abort codes ------------------------------------------------------------------------
ABORT_TIMEOUT = 0x05040000
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_PARAM_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_VALUE_RANGE = 0x06090030
ABORT_GENERAL = 0x08000000
ABORT_DEVICE_STATE = 0x08000022
#: the aborts that mean "this object is not there" (a master may treat it as optional)
ABORT_NOT_FOUND = (ABORT_NO_OBJECT, ABORT_NO_SUBINDEX)


def abort_text(code: int) -> str:
    """``0x06090030 (Value range of parameter exceeded)``: an SDO abort code for messages, its
    text from canopen's table (``canopen.sdo.exceptions.SdoAbortedError.CODES``)."""
    from canopen.sdo.exceptions import SdoAbortedError  # only on this (error) path

    return f"0x{code:08X} ({SdoAbortedError.CODES.get(code, 'abort')})"


__all__ = [n for n in dir() if n.isupper() or n in (
    "NmtState", "PdoMap", "abort_text", "compile_map", "emcy_meaning", "emcy_text", "entry_for",
    "error_register", "heartbeat_payload", "map_entry", "nmt_state_name", "pack_emcy",
    "split_entry", "unpack_emcy")]
