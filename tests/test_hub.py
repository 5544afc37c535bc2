"""Tests for virtual_servo.hub: a loopback CAN hub speaking socketcand.

Every hub binds 127.0.0.1 port 0; every python-can bus is shut down and every
hub stopped (thread joined) by the fixtures.
"""

from __future__ import annotations

import logging
import os
import re
import selectors
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from virtual_servo.hub import CanHub, is_loopback_host, warn_if_exposed

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------- helpers
def wait_for(pred, timeout=3.0, interval=0.005):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval)
    return pred()


@pytest.fixture
def make_hub():
    hubs = []

    def make(**kw):
        h = CanHub(host="127.0.0.1", port=0, **kw).start()
        hubs.append(h)
        return h

    yield make
    for h in hubs:
        h.stop()
        assert h._thread is None or not h._thread.is_alive()


@pytest.fixture
def hub(make_hub):
    return make_hub()


@pytest.fixture
def buses():
    made = []

    def make(hub, channel="can0", **kw):
        host, port = hub.address
        b = can.Bus(interface="socketcand", host=host, port=port, channel=channel, **kw)
        made.append(b)
        return b

    yield make
    for b in made:
        b.shutdown()


@pytest.fixture
def raw_socks():
    made = []

    def make(hub, rcvbuf=None):
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.settimeout(3.0)
        s.connect(hub.address)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()


def expect(sock, msg: bytes):
    """Read exactly like python-can's client does: one recv, exact compare."""
    got = sock.recv(256)
    assert got == msg


def raw_handshake(sock, channel=b"can0"):
    expect(sock, b"< hi >")
    sock.sendall(b"< open " + channel + b" >")
    expect(sock, b"< ok >")
    sock.sendall(b"< rawmode >")
    expect(sock, b"< ok >")


def std(can_id, data=b""):
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def ext(can_id, data=b""):
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=True)


def assert_same_frame(got, sent, t0=None, t1=None):
    assert got is not None, f"expected {sent}"
    assert got.arbitration_id == sent.arbitration_id
    assert got.is_extended_id == sent.is_extended_id
    assert got.dlc == len(sent.data)
    assert bytes(got.data) == bytes(sent.data)
    assert not got.is_error_frame and not got.is_remote_frame
    if t0 is not None:
        assert t0 - 0.01 <= got.timestamp <= t1 + 0.01


def assert_silent(*bs, timeout=0.15):
    for b in bs:
        m = b.recv(timeout)
        assert m is None, f"unexpected frame {m}"


FRAMES = [
    std(0x000),
    std(0x123, b"\x01\x02"),
    std(0x7FF, bytes(range(0xF8, 0x100))),
    ext(0x00000001, b"\xaa"),
    ext(0x00000123, b"\x00\x10\x0f"),       # small value, still extended
    ext(0x1FFFFFFF, bytes(range(8))),
    ext(0x18FF50E5),
]


# ------------------------------------------------------------------ tests
def test_two_clients_exchange_std_and_ext_both_ways(hub, buses):
    a, b = buses(hub), buses(hub)
    for src, dst in ((a, b), (b, a)):
        t0 = time.time()
        for m in FRAMES:
            src.send(m)
        for m in FRAMES:
            assert_same_frame(dst.recv(2.0), m, t0, time.time())
    assert_silent(a, b)  # nobody got its own frames back
    st = hub.stats
    assert st["frames_received"] == 2 * len(FRAMES)
    assert st["frames_forwarded"] == 2 * len(FRAMES)
    assert st["frames_dropped"] == 0 and st["garbage_events"] == 0
    assert st["clients_connected_total"] == 2 and st["clients_connected"] == 2


def test_frame_sent_right_after_connect_is_not_lost(hub, buses):
    # b is still inside its handshake grace when a sends: the frame is held, not lost
    a, b = buses(hub), buses(hub)
    a.send(std(0x42, b"\x07"))
    assert_same_frame(b.recv(2.0), std(0x42, b"\x07"))


def test_fd_length_payload_and_remote_request(hub, buses):
    a, b = buses(hub), buses(hub)
    a.send(can.Message(arbitration_id=0x321, data=bytes(range(64)), is_fd=True,
                       is_extended_id=False))
    got = b.recv(2.0)
    assert got.arbitration_id == 0x321 and bytes(got.data) == bytes(range(64))
    # python-can's client writes a remote frame as "< send 701 1  >"; the protocol
    # has no RTR flag, so the hub forwards it as a frame with the bytes given (none)
    a.send(can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1,
                       is_extended_id=False))
    got = b.recv(2.0)
    assert got.arbitration_id == 0x701 and got.dlc == 0 and not got.is_extended_id


def test_three_clients_broadcast_to_the_other_two(hub, buses):
    a, b, c = buses(hub), buses(hub), buses(hub)
    for src, others in ((a, (b, c)), (b, (a, c)), (c, (a, b))):
        sent = [std(0x100 + i, bytes([i])) for i in range(5)] + [ext(0x1ABCDE0, b"\x01\x02")]
        for m in sent:
            src.send(m)
        for o in others:
            for m in sent:
                assert_same_frame(o.recv(2.0), m)
        assert_silent(src)
    assert hub.stats["frames_forwarded"] == 3 * 6 * 2


def test_channels_are_separate_buses_and_names_are_checked(make_hub, buses):
    hub = make_hub()
    a0, a1, b0 = buses(hub, "can0"), buses(hub, "can1"), buses(hub, "can0")
    a0.send(std(0x10, b"\x01"))
    assert_same_frame(b0.recv(2.0), std(0x10, b"\x01"))
    assert_silent(a1)
    restricted = make_hub(channel_names=["can0"])
    with pytest.raises(can.CanError):
        buses(restricted, "vcan7")
    buses(restricted, "can0")


def test_misbehaving_clients_do_not_disturb_good_ones(hub, buses, raw_socks, caplog):
    caplog.set_level(logging.DEBUG, logger="virtual_servo.hub")
    a, b = buses(hub), buses(hub)
    a.send(std(0x1, b"\x01"))
    assert_same_frame(b.recv(2.0), std(0x1, b"\x01"))

    # 1. garbage before the handshake, then a handshake, then bad frames
    g = raw_socks(hub)
    expect(g, b"< hi >")
    g.sendall(b"\x00\xff\xfe not protocol\r\n<<>< rawmode >< send 123 1 1 >< open >")
    g.sendall(b"< open can0 >")
    expect(g, b"< ok >")
    g.sendall(b"< rawmode >")
    expect(g, b"< ok >")
    bad = [
        b"< send 123 2 zz 01 >",                    # bad hex
        b"< send 123 2 0x1 2 >",                    # bad hex (prefix)
        b"< send 800 1 1 >",                        # std id out of range
        b"< send 20000000 1 1 >",                   # ext id out of range
        b"< send 123 1 1 2 >",                      # more data than dlc
        b"< send 123 41 >",                         # dlc > 64
        b"< send 123 1 123 >",                      # 3-digit data byte
        b"< send " + b"1" * 100 + b" 1 1 >",        # overlong token
        b"< send \xc3\xa9 1 1 >",                   # non-ASCII
        b"< send >", b"<>", b"< bogus command >", b"< open can0 >",
        b"junk between commands",
    ]
    g.sendall(b"".join(bad))
    # a valid frame from the same client, split over several segments, still works
    for part in (b"< se", b"nd 1F", b"FFFFFF 2 de", b" ad >"):
        g.sendall(part)
        time.sleep(0.01)
    for dst in (a, b):
        assert_same_frame(dst.recv(2.0), ext(0x1FFFFFFF, b"\xde\xad"))

    # 2. vanish mid-handshake (orderly close and RST), and mid-frame
    v1 = raw_socks(hub)
    expect(v1, b"< hi >")
    v1.sendall(b"< open can0 >")
    v1.close()
    v2 = raw_socks(hub)
    v2.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    v2.sendall(b"< open ca")
    v2.close()                                       # RST
    v3 = raw_socks(hub)
    raw_handshake(v3)
    v3.sendall(b"< send 123 2 01")
    v3.close()
    v4 = raw_socks(hub)
    v4.close()                                       # never reads "< hi >"

    # 3. a huge token without '>' gets that client dropped
    h = raw_socks(hub)
    expect(h, b"< hi >")
    try:
        h.sendall(b"< open " + b"A" * (70 * 1024))
        assert h.recv(256) == b""                    # the hub closed it
    except (ConnectionResetError, BrokenPipeError):
        pass

    assert wait_for(lambda: hub.stats["clients_dropped"] == 1
                    and hub.stats["clients_connected"] == 3)
    st = hub.stats
    assert st["garbage_events"] >= len(bad) + 3
    assert any("disconnecting" in r.getMessage() for r in caplog.records)
    assert any("garbage" in r.getMessage() for r in caplog.records)

    # the good clients never saw any of it, and still work both ways
    assert_silent(a, b)
    for src, dst in ((a, b), (b, a)):
        for m in FRAMES:
            src.send(m)
        for m in FRAMES:
            assert_same_frame(dst.recv(2.0), m)
    assert_silent(a, b)
    # and a newcomer still gets in
    c = buses(hub)
    a.send(std(0x55))
    assert_same_frame(c.recv(2.0), std(0x55))
    assert_same_frame(b.recv(2.0), std(0x55))


class Flooder:
    def __init__(self, bus):
        self.bus, self.n = bus, 0
        self.stop = threading.Event()
        self.error = None
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        try:
            while not self.stop.is_set():
                self.bus.send(std(0x3A0 + (self.n & 0xF), self.n.to_bytes(4, "little")))
                self.n += 1
                if self.n % 32 == 0:
                    time.sleep(0)   # let the other threads of this process have the GIL
        except Exception as exc:  # noqa: BLE001 (kept for the test to re-raise)  # pragma: no cover
            self.error = exc

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)
        assert not self.thread.is_alive()
        assert self.error is None


def test_handshake_while_another_client_floods(hub, buses):
    flood_bus = buses(hub)
    with Flooder(flood_bus) as fl:
        assert wait_for(lambda: fl.n > 1000)
        for _ in range(10):
            host, port = hub.address
            c = can.Bus(interface="socketcand", host=host, port=port, channel="can0")
            try:
                m = c.recv(2.0)  # it went live and gets the flood
                assert m is not None and 0x3A0 <= m.arbitration_id <= 0x3AF
            finally:
                c.shutdown()
    assert hub.stats["clients_connected_total"] == 11


def test_rawmode_ok_is_alone_within_grace_even_under_flood(make_hub, buses, raw_socks):
    hub = make_hub(grace=0.3)
    with Flooder(buses(hub)) as fl:
        assert wait_for(lambda: fl.n > 1000)
        s = raw_socks(hub)
        expect(s, b"< hi >")
        s.sendall(b"< open can0 >")
        expect(s, b"< ok >")
        s.sendall(b"< rawmode >")
        time.sleep(0.1)             # a slow client: the reply sits in its buffer
        expect(s, b"< ok >")        # ... and still nothing is glued to it
        assert s.recv(4096).startswith(b"< frame 3A")   # after the grace: the flood


def test_slow_client_drops_only_its_own_frames(make_hub, buses, raw_socks):
    hub = make_hub(max_queue=16 * 1024)
    a, b = buses(hub), buses(hub)
    slow = raw_socks(hub, rcvbuf=4096)
    raw_handshake(slow)             # ... then never reads again
    slow.sendall(b"< echo >")       # go live right away (no grace wait)
    n = 0
    deadline = time.monotonic() + 6.0
    while hub.stats["frames_dropped"] == 0 and time.monotonic() < deadline:
        batch = [std(n + i & 0x7FF, (n + i).to_bytes(4, "little")) for i in range(200)]
        for m in batch:
            a.send(m)               # never blocks on the slow client
        for m in batch:
            assert_same_frame(b.recv(2.0), m)   # the fast client gets every frame
        n += len(batch)
    peer = "%s:%d" % slow.getsockname()

    def counts():
        info = {i["peer"]: i for i in hub.client_info()}
        return (info[peer]["dropped"], hub.stats["frames_dropped"],
                sum(i["dropped"] for i in info.values()), info[peer]["queued"])

    # the counts are read while the hub may still be forwarding the last batch: they agree
    # once it has (every frame dropped is the slow client's)
    assert wait_for(lambda: len(set(counts()[:3])) == 1, timeout=20), counts()
    dropped, _, _, queued = counts()
    assert dropped > 0 and queued <= 16 * 1024


def test_echo_flood_from_a_client_that_never_reads_is_bounded(make_hub, buses, raw_socks):
    """Replies count against the per-client output bound like frames do: beyond it they are
    dropped and counted, and the other clients go on."""
    hub = make_hub(max_queue=4096)
    a, b = buses(hub), buses(hub)
    flood = raw_socks(hub, rcvbuf=4096)
    raw_handshake(flood)            # ... then never reads again
    chunk = b"< echo >" * 8192
    sent = 0
    while hub.stats["replies_dropped"] == 0 and sent < 64 * 1024 * 1024:
        flood.sendall(chunk)        # the hub reads on: input is never the limit here
        sent += len(chunk)
        wait_for(lambda: hub.stats["replies_dropped"] > 0, timeout=0.01)
    assert hub.stats["replies_dropped"] > 0, f"{sent} bytes of echoes, none dropped"
    peer = "%s:%d" % flood.getsockname()

    def mine():
        return {i["peer"]: i for i in hub.client_info()}[peer]

    assert mine()["queued"] <= 4096
    # the hub still reads the echoes already sent while the counts are read: every reply
    # dropped is this client's once it has read them all
    assert wait_for(lambda: mine()["replies_dropped"] == hub.stats["replies_dropped"],
                    timeout=20), (mine()["replies_dropped"], hub.stats["replies_dropped"])
    assert mine()["queued"] <= 4096
    a.send(std(0x55, b"\x01"))
    assert_same_frame(b.recv(2.0), std(0x55, b"\x01"))
    b.send(std(0x56))
    assert_same_frame(a.recv(2.0), std(0x56))


def test_repeated_refused_open_without_reading_is_bounded(make_hub, raw_socks):
    hub = make_hub(max_queue=1024, channel_names=["can0"])
    s = raw_socks(hub, rcvbuf=4096)
    sent = 0
    while hub.stats["replies_dropped"] == 0 and sent < 64 * 1024 * 1024:
        s.sendall(b"< open nope >" * 8192)   # each one answered "< error ... >"
        sent += 13 * 8192
        wait_for(lambda: hub.stats["replies_dropped"] > 0, timeout=0.01)
    assert hub.stats["replies_dropped"] > 0
    assert all(i["queued"] <= 1024 for i in hub.client_info())


def test_port_in_use_is_a_clear_error():
    from virtual_servo.hub import HubAddressError

    with CanHub(port=0) as first:
        with pytest.raises(HubAddressError, match=r"cannot listen on 127\.0\.0\.1:\d+: port "
                                                  r"already in use"):
            CanHub(port=first.address[1]).start()
    with pytest.raises(HubAddressError, match=r"port must be 0\.\.65535"):
        CanHub(port=70000).start()


def test_in_process_attachment_exchanges_frames_with_tcp_clients(hub, buses):
    local = hub.attach("can0")
    other = hub.attach("can1")
    try:
        a = buses(hub)
        a.send(std(0x70))                 # a goes live
        assert_same_frame(local.recv(2.0), std(0x70))
        for m in FRAMES:
            local.send(m)                 # from this (non-hub) thread: queued, hub woken
        for m in FRAMES:
            assert_same_frame(a.recv(2.0), m)
        for m in FRAMES:
            a.send(m)
        for m in FRAMES:
            assert_same_frame(local.recv(2.0), m)
        assert local.recv(0.05) is None and other.recv(0.05) is None  # no echo, other channel
    finally:
        local.shutdown()
        other.shutdown()
    a.send(std(0x71))
    assert wait_for(lambda: hub.stats["frames_received"] >= 2 * len(FRAMES) + 2)


def test_in_process_handler_answers_in_the_hub_thread_in_one_write(hub, buses, raw_socks):
    """A handler's answers to one read go out together: the SYNC of a master comes back as
    the node's TPDOs in the same write."""
    local = hub.attach("can0")
    seen = []

    def handler(msg):
        seen.append(threading.current_thread() is hub._thread)
        if msg.arbitration_id == 0x080:
            for cob in (0x185, 0x285, 0x385):
                local.send(std(cob, b"\x01\x02"))

    local.set_handler(handler)
    try:
        s = raw_socks(hub)
        raw_handshake(s)
        s.sendall(b"< send 205 2 1 2 >< send 080 0 >")
        got = s.recv(4096)            # one write of ~110 bytes on loopback: one read
        assert re.fullmatch(rb"(< frame [123]85 \d+\.\d{6} 0102 >){3}", got), got
        assert [int(m) for m in re.findall(rb"< frame (\d)85", got)] == [1, 2, 3]
        assert seen == [True, True]
        assert wait_for(lambda: hub.stats["frames_received"] == 5)
    finally:
        local.shutdown()


def test_tcp_nodelay_and_round_trip(hub, buses):
    a, b = buses(hub), buses(hub)
    info = hub.client_info()
    assert len(info) == 2 and all(i["nodelay"] for i in info)
    b.send(std(0x12))               # b goes live now instead of after the 50 ms grace
    assert_same_frame(a.recv(2.0), std(0x12))
    rtts = []
    for i in range(200):
        m = std(0x10, i.to_bytes(2, "little"))
        t = time.perf_counter()
        a.send(m)
        got = b.recv(2.0)
        b.send(std(0x11, bytes(got.data)))
        back = a.recv(2.0)
        rtts.append(time.perf_counter() - t)
        assert back.arbitration_id == 0x11 and bytes(back.data) == bytes(m.data)
    med = statistics.median(rtts)
    print(f"\nhub ping-pong round trip over 200: median {med * 1e6:.0f} us, "
          f"max {max(rtts) * 1e6:.0f} us")
    assert med < 0.010  # Nagle/delayed-ACK stalls would show as ~40 ms


def test_idle_hub_does_not_spin(hub, buses, raw_socks):
    buses(hub), buses(hub)  # two connected clients, idle
    s = raw_socks(hub)
    raw_handshake(s)                # one client still inside its grace
    c0 = time.process_time()
    time.sleep(0.4)
    assert time.process_time() - c0 < 0.05
    assert all(i["live"] for i in hub.client_info())


def test_stop_closes_clients_and_is_idempotent(make_hub, raw_socks):
    hub = make_hub()
    s = raw_socks(hub)
    raw_handshake(s)
    assert wait_for(lambda: hub.stats["clients_connected"] == 1)
    hub.stop()
    assert not hub._thread.is_alive()
    assert s.recv(256) == b""
    hub.stop()
    with pytest.raises(OSError):
        socket.create_connection(hub.address, timeout=1).close()


def test_context_manager_and_address():
    hub = CanHub()
    with pytest.raises(RuntimeError):
        _ = hub.address
    with hub as h:
        host, port = h.address
        assert host == "127.0.0.1" and port > 0
        b = can.Bus(interface="socketcand", host=host, port=port, channel="can0")
        b.shutdown()
    assert not hub._thread.is_alive()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_cli_ready_line_and_clean_exit_on_signal(sig):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.Popen(
        [sys.executable, "-m", "virtual_servo.hub", "--port", "0"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        assert sel.select(8.0), "no ready line"
        sel.close()
        line = proc.stdout.readline().decode()
        mo = re.fullmatch(r"hub listening on 127\.0\.0\.1:(\d+)\n", line)
        assert mo, line
        port = int(mo.group(1))
        a = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        b = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="can0")
        try:
            a.send(ext(0x1234567, b"\x01"))
            assert_same_frame(b.recv(2.0), ext(0x1234567, b"\x01"))
        finally:
            a.shutdown()
            b.shutdown()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=5)
        assert proc.returncode == 0, err.decode()
        assert out == b""                       # exactly one line on stdout
        assert b"Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_non_loopback_host_warns(caplog):
    caplog.set_level(logging.WARNING, logger="virtual_servo.hub")
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert is_loopback_host(host)
        assert warn_if_exposed(host) is False
    assert not caplog.records
    for host in ("0.0.0.0", "", "::", "192.168.1.10"):   # checked only, never bound
        assert not is_loopback_host(host)
    assert warn_if_exposed("0.0.0.0") is True
    rec = [r for r in caplog.records if r.name == "virtual_servo.hub"]
    assert len(rec) == 1 and rec[0].levelno == logging.WARNING
    assert "network" in rec[0].getMessage() and "0.0.0.0" in rec[0].getMessage()


def test_default_bind_does_not_warn(make_hub, caplog):
    caplog.set_level(logging.WARNING, logger="virtual_servo.hub")
    hub = make_hub()
    assert hub.address[0] == "127.0.0.1"
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
