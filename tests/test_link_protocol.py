"""The link protocol (hil.link.protocol), the transport interface over loopback UDP
(hil.link.transport, hil.link.udp) and the impairment layer (hil.link.impair)."""
from __future__ import annotations

import struct
import time

import pytest

from hil.link import protocol as P
from hil.link.impair import STAMPS, Impairment
from hil.link.transport import Arrival
from hil.link.udp import AddressError, UdpTransport, check_address, parse_address

KEY = b"0123456789abcdef0123456789abcdef"


def _pair(key: bytes = KEY, session: int = 7):
    a = UdpTransport(("127.0.0.1", 0))
    b = UdpTransport(("127.0.0.1", 0), peer=a.address)
    a.set_session(session, key, b.address)
    b.set_session(session, key, a.address)
    return a, b


def _drain(t, timeout_s: float = 5.0, want: int = 1):
    """take_newest until ``want`` datagrams were read or the timeout passes (generous: a
    busy machine)."""
    got = None
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        t.wait(0.05)
        r = t.take_newest()
        got = r or got
        if t.counts["received"] >= want:
            break
    return got


def test_pack_unpack_round_trip_every_kind():
    cases = {P.Kind.HELLO: (1, 0.001, b"n" * 16, 0.0, 0.0, 3, 1.0, 50, 1000,
                            b"t" * 16),
             P.Kind.WELCOME: (b"r" * 16, 50), P.Kind.COMMAND: (1.5, 0.1, P.CMD_ARMING),
             P.Kind.FEEDBACK: (0.01, 0.2, -0.3, 1.0, 2.0, float("nan"), 0.1, 3),
             P.Kind.BCOMMAND: tuple(0.5 * i for i in range(P.BILATERAL_FWD + 1)) + (1,),
             P.Kind.BFEEDBACK: tuple(-0.25 * i for i in range(P.BILATERAL_BWD + 2)) + (6,),
             P.Kind.REFUSE: "refused: why", P.Kind.BYE: "done"}
    assert set(cases) == set(P.Kind)
    for kind, payload in cases.items():
        data = P.pack(KEY, kind, 9, 42, 1.25, 41, 0.0005, payload)
        assert len(data) <= P.MAX_DATAGRAM
        d = P.unpack(KEY, data)
        assert (d.kind, d.session, d.seq, d.send_time_s, d.echo_seq, d.echo_held_s) == (
            kind, 9, 42, 1.25, 41, 0.0005)
        if kind == P.Kind.FEEDBACK:
            assert d.payload[:5] == payload[:5] and d.payload[7] == 3
        else:
            assert d.payload == payload


def test_unpack_refuses_bad_tag_size_version_and_layout():
    data = P.pack(KEY, P.Kind.COMMAND, 1, 1, 0.0, payload=(1.0, 0.0, 0))
    with pytest.raises(P.ProtocolError) as e:
        P.unpack(b"another key of enough length!!!!", data)
    assert e.value.counter == "forged"
    flipped = bytearray(data)
    flipped[P.HEADER.size] ^= 1  # one payload bit
    with pytest.raises(P.ProtocolError, match="tag"):
        P.unpack(KEY, bytes(flipped))
    with pytest.raises(P.ProtocolError) as e:
        P.unpack(KEY, b"x" * (P.MAX_DATAGRAM + 1))
    assert e.value.counter == "oversized"
    # a well-signed datagram of another version, and one with a payload of the wrong size
    head = P.HEADER.pack(P.MAGIC, P.VERSION + 1, P.Kind.COMMAND, 1, 1, 0.0, -1, 0.0)
    body = head + P.COMMAND.pack(1.0, 0.0, 0)
    import hashlib
    import hmac

    with pytest.raises(P.ProtocolError) as e:
        P.unpack(KEY, body + hmac.new(KEY, body, hashlib.sha256).digest())
    assert e.value.counter == "version"
    head = P.HEADER.pack(P.MAGIC, P.VERSION, P.Kind.COMMAND, 1, 1, 0.0, -1, 0.0)
    body = head + struct.pack("<d", 1.0)
    with pytest.raises(P.ProtocolError, match="payload of 8 bytes"):
        P.unpack(KEY, body + hmac.new(KEY, body, hashlib.sha256).digest())


def test_session_keys_differ_by_nonce_and_session():
    k = P.session_key(KEY, b"m" * 16, b"r" * 16, 5)
    assert k != P.session_key(KEY, b"m" * 16, b"s" * 16, 5)
    assert k != P.session_key(KEY, b"m" * 16, b"r" * 16, 6)
    assert k != P.session_key(b"", b"m" * 16, b"r" * 16, 5)


def test_replay_window_classifies():
    w = P.ReplayWindow()
    assert [w.check(s) for s in (1, 3, 2, 3, 2, 1)] == [
        "new", "new", "reordered", "replayed", "replayed", "replayed"]
    assert w.check(200) == "new"
    assert w.check(200 - P.REPLAY_WINDOW) == "late"
    assert w.check(199) == "reordered"


def test_transport_newest_only_and_counters():
    a, b = _pair()
    try:
        for u in (1.0, 2.0, 3.0):
            b.send(P.Kind.COMMAND, (u, 0.0, 0))
        got = _drain(a, want=3)
        assert got is not None and got.datagram.payload[0] == 3.0
        assert a.counts["delivered"] >= 1
        assert a.counts["received"] == 3
        assert a.counts["superseded"] + a.counts["delivered"] == 3
    finally:
        a.close()
        b.close()


def test_transport_counts_forged_replayed_oversized_wrong_session_foreign():
    a, b = _pair()
    other = UdpTransport(("127.0.0.1", 0), peer=a.address)
    try:
        good = P.pack(KEY, P.Kind.COMMAND, 7, 100, 0.0, payload=(1.0, 0.0, 0))
        b.sock.sendto(good, a.address)
        b.sock.sendto(good, a.address)  # replayed
        b.sock.sendto(good[:-1] + bytes([good[-1] ^ 1]), a.address)  # forged tag
        b.sock.sendto(b"\0" * 1400, a.address)  # oversized
        b.sock.sendto(P.pack(KEY, P.Kind.COMMAND, 8, 101, 0.0, payload=(9.0, 0.0, 0)),
                      a.address)  # another session
        other.sock.sendto(P.pack(KEY, P.Kind.COMMAND, 7, 102, 0.0, payload=(9.0, 0.0, 0)),
                          a.address)  # the right key from another address
        delivered = []
        t_end = time.monotonic() + 5.0
        while a.counts["received"] < 6 and time.monotonic() < t_end:
            a.wait(0.05)
            r = a.take_newest()
            if r is not None:
                delivered.append(r.datagram.payload[0])
        c = a.counts
        assert delivered == [1.0]
        assert (c["replayed"], c["forged"], c["oversized"], c["wrong_session"],
                c["foreign"]) == (1, 1, 1, 1, 1)
    finally:
        for t in (a, b, other):
            t.close()


def test_handshake_kinds_go_to_control_with_the_handshake_key():
    a, b = _pair()
    try:
        b.send(P.Kind.HELLO, (1, 0.001, b"n" * 16, 0.0, 0.0, 0, 1.0, 50, 10, P.NO_TERMS))
        assert _drain(a) is None
        assert len(a.control) == 1 and a.control[0].datagram.kind == P.Kind.HELLO
    finally:
        a.close()
        b.close()


def test_addresses_and_keys(tmp_path):
    assert parse_address("udp://127.0.0.1:5000") == ("127.0.0.1", 5000)
    assert parse_address("udp://[::1]:5000") == ("::1", 5000)
    for bad in ("tcp://127.0.0.1:1", "udp://127.0.0.1", "127.0.0.1:5", "udp://h:99999"):
        with pytest.raises(AddressError):
            parse_address(bad)
    with pytest.raises(AddressError, match="not a loopback address, and no pre-shared key"):
        check_address("udp://192.0.2.1:5000", b"", "--listen")
    assert check_address("udp://192.0.2.1:5000", KEY, "--listen") == ("192.0.2.1", 5000)
    short = tmp_path / "short.key"
    short.write_bytes(b"abc\n")
    with pytest.raises(P.KeyError_, match="need at least 16"):
        P.read_key_file(str(short))
    with pytest.raises(P.KeyError_, match="No such file"):
        P.read_key_file(str(tmp_path / "none.key"))
    good = tmp_path / "good.key"
    good.write_bytes(KEY + b"\n")
    assert P.read_key_file(str(good)) == KEY


def test_impairment_delays_loses_and_keeps_stamps():
    d = P.Datagram(P.Kind.COMMAND, 1, 5, 0.25, 3, 0.001, (2.0, 0.0, 0))
    imp = Impairment(3, 0.001, 1.0)
    imp.push(1.0, 0.1, Arrival(d, 10.0, None), d.payload)
    assert imp.receive(1.099) is None
    row = imp.receive(1.1)
    assert row is not None
    assert list(row[:STAMPS]) == [5, 0.25, 3, 0.001, 10.0] and row[STAMPS] == 2.0
    lossy = Impairment(3, 0.001, 1.0, loss_probability=0.5, seed=1)
    for i in range(200):
        lossy.push(i * 0.001, 0.0, Arrival(d, 0.0, None), d.payload)
        lossy.receive(i * 0.001)
    s = lossy.stats()
    assert s["sent"] == 200 and 0 < s["lost"] < 200 and s["delivered"] == 200 - s["lost"]


def test_remote_cycle_records_the_echo_round_trip_and_its_age():
    """LoopCore.remote_cycle (the master node's stages): the round trip measured from the echo
    is rtt_true when delivered and grows one period per cycle without newer feedback."""
    from hil._cycle import ALL_COLUMNS
    from hil.config import load_config
    from hil.session import Session

    cfg = load_config("configs/scenarios/thesis2-smith-right-delay.yaml",
                      ["duration_s=0.05"])
    s = Session(cfg)
    core, ts = s.core, cfg.sample_time_s
    col = {c: i for i, c in enumerate(ALL_COLUMNS)}
    news = [True, False, False, True, False]
    for k, new in enumerate(news):
        u = core.remote_cycle(new, 0.001 * k, 0.0, 0.0, float(k), 0.2 if new else float("nan"),
                              0.5, 0.1, float("nan"), new, 0.0)
        assert u == s.master.u
    rtt = [s.rec[k, col["rtt_true"]] for k in range(len(news))]
    assert rtt == pytest.approx([0.2, 0.2 + ts, 0.2 + 2 * ts, 0.2, 0.2 + ts])
    assert s.rec[2, col["x"]] == 0.0 and s.rec[3, col["x"]] == pytest.approx(0.003)
    assert s.rec[3, col["f_applied"]] == 0.5 and s.rec[3, col["f_dis"]] == 0.1
    assert [s.rec[k, col["fresh"]] for k in range(len(news))] == [1.0, 0.0, 0.0, 1.0, 0.0]
    s.drive.close()


def test_udp_transport_config_checks():
    from hil.config import ConfigError, load_config

    path = "configs/scenarios/thesis2-smith-right-delay.yaml"
    with pytest.raises(ConfigError, match="needs the robot node's address"):
        load_config(path, ["link.transport=udp", "clock=realtime"])
    with pytest.raises(ConfigError, match="runs on the wall clock"):
        load_config(path, ["link.transport=udp", "link.robot=udp://127.0.0.1:47000"])
    with pytest.raises(ConfigError, match="not a loopback address"):
        load_config(path, ["link.transport=udp", "link.robot=udp://192.0.2.1:47000",
                           "clock=realtime"])
    cfg = load_config(path, ["link.transport=udp", "link.robot=udp://127.0.0.1:47000",
                             "clock=realtime"])
    assert cfg.link.transport == "udp"
    assert load_config(path).link.transport == "emulated"  # the default is unchanged


def test_bilateral_over_a_real_link_needs_the_wall_clock_and_the_robots_address():
    from hil.bilateral import load_bilateral
    from hil.config import ConfigError

    path = "configs/scenarios/bilateral5b-self-correcting-sine.yaml"
    with pytest.raises(ConfigError, match="runs on the wall clock: set clock: realtime") as e:
        load_bilateral(path, ["link.transport=udp", "link.robot=udp://127.0.0.1:47000"])
    assert e.value.key == "clock"
    with pytest.raises(ConfigError, match="needs the robot node's address"):
        load_bilateral(path, ["link.transport=udp", "clock=realtime"])
    loaded = load_bilateral(path, ["link.transport=udp", "link.robot=udp://127.0.0.1:47000",
                                   "clock=realtime"])
    assert loaded.master.link.transport == "udp" and loaded.master.clock == "realtime"


def test_command_datagram_bytes_as_documented():
    """The wire layout of docs/link-protocol.md §1 and §3.4, byte for byte (a COMMAND of
    session 0x0102030405060708, seq 42, sent at 1.5 s, echoing 41 held 0.25 s, u = 2 N,
    emulated delay 0.125 s, flag ARMING), its tag under KEY."""
    data = P.pack(KEY, P.Kind.COMMAND, 0x0102030405060708, 42, 1.5, 41, 0.25, (2.0, 0.125, 1))
    expected = bytes.fromhex(
        "534c"  # magic "SL"
        "02" "04"  # version 2, COMMAND
        "0807060504030201"  # session
        "2a00000000000000"  # seq 42
        "000000000000f83f"  # send time 1.5 s
        "2900000000000000"  # echo seq 41
        "000000000000d03f"  # echo held 0.25 s
        "0000000000000040" "000000000000c03f" "01000000"  # u 2 N, delay 0.125 s, flags
        "020e9846e583378f176b9dab0a600b5f22bf06e5d5bcbfb0bf418ac3dbfce2f3")  # HMAC-SHA256
    assert data == expected
    assert len(data) == P.HEADER.size + P.COMMAND.size + P.TAG_SIZE == 96


def test_the_in_process_session_refuses_a_real_link():
    from hil.config import load_config
    from hil.session import Session

    cfg = load_config("configs/scenarios/thesis2-smith-right-delay.yaml",
                      ["link.transport=udp", "link.robot=udp://127.0.0.1:47000",
                       "clock=realtime"])
    with pytest.raises(ValueError, match="a real link runs as two nodes"):
        Session(cfg)
