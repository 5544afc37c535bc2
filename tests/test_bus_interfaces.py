"""Drive YAML bus sections reach python-can's own interfaces unchanged."""
import can
import pytest

from drivers.base import DriveTimeout
from drivers.canopen_drive import bus_description, open_bus
from hil.config import BusConfig


def test_slcan_bus_from_config_over_pyserial_loop():
    # slcan goes through pyserial's serial_for_url: loop:// echoes what is written
    bus = open_bus(BusConfig(interface="slcan", channel="loop://", bitrate=1000000))
    try:
        bus.send(can.Message(arbitration_id=0x205, data=b"\x0f\x00\x10\x00", is_extended_id=False))
        msg = bus.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x205 and msg.data == b"\x0f\x00\x10\x00"
    finally:
        bus.shutdown()


def test_hilsync_is_registered_with_python_can():
    a = can.Bus(interface="hilsync", channel="reg-test")
    b = can.Bus(interface="hilsync", channel="reg-test")
    try:
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert b.recv(0.5).arbitration_id == 0x80
        assert a.recv(0.0) is None  # no own frames by default
    finally:
        a.shutdown()
        b.shutdown()


def test_unreachable_bus_is_a_clear_drive_timeout():
    cfg = BusConfig(interface="socketcand", channel="can0",
                    options={"host": "127.0.0.1", "port": 1, "tcp_tune": False})
    with pytest.raises(DriveTimeout) as err:
        open_bus(cfg)
    assert bus_description(cfg) in str(err.value)
