"""The zenoh transport (``link.transport: zenoh``): the addresses, the datagrams' checks over
zenoh (the same as over UDP: the transport only moves bytes), a second master answered on its
own key, and the split loop as two processes over zenoh on loopback.

No timing asserts: deadlines only bound the waits on a busy machine."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.link import protocol as P
from hil.link.endpoints import check_link_address, master_transport, robot_transport
from hil.link.udp import AddressError

zenoh = pytest.importorskip("zenoh")

from test_link_nodes import TIMEOUT, finish, master_cmd, start_robot  # noqa: E402

from hil.link.zenoh_link import parse_zenoh_address  # noqa: E402 (after the skip)

KEY = b"test-link-key-0123456789abcdef"


def test_addresses_parse_and_refuse_in_one_line():
    a = parse_zenoh_address("zenoh+tcp://127.0.0.1:7447/lab/axis-1")
    assert (a.proto, a.host, a.port, a.prefix) == ("tcp", "127.0.0.1", 7447, "lab/axis-1")
    assert a.endpoint == "tcp/127.0.0.1:7447"
    assert parse_zenoh_address("zenoh+udp://[::1]:9").endpoint == "udp/[::1]:9"
    assert parse_zenoh_address("zenoh+tcp://127.0.0.1:1").prefix == "smith-hil"
    for bad, word in (("zenoh+tcp://127.0.0.1", "no port"),
                      ("zenoh+tcp://127.0.0.1:x", "port"),
                      ("zenoh+tcp://127.0.0.1:1/a/**", "key prefix"),
                      ("zenoh+tcp://127.0.0.1:1/a?b=1", "key prefix"),
                      ("zenoh+quic://127.0.0.1:1", "expected")):
        with pytest.raises(AddressError, match=word):
            check_link_address(bad, b"", "link.robot")
    with pytest.raises(AddressError, match="no pre-shared key"):
        check_link_address("zenoh+tcp://192.0.2.1:7447", b"", "link.robot")
    assert check_link_address("zenoh+tcp://192.0.2.1:7447", KEY, "link.robot") == "zenoh"
    with pytest.raises(AddressError, match=r"a udp address, but link\.transport is zenoh"):
        check_link_address("udp://127.0.0.1:1", b"", "link.robot", "zenoh")


def test_a_config_with_an_address_of_the_other_transport_names_the_key():
    from hil.config import ConfigError, load_config
    from virtual_servo.testing import ROOT

    with pytest.raises(ConfigError) as e:
        load_config(ROOT / "configs/scenarios/thesis2-smith-right-delay.yaml",
                    ["clock=realtime", "link.transport=zenoh",
                     "link.robot=udp://127.0.0.1:47000"])
    assert "link.robot" in str(e.value) and "link.transport is zenoh" in str(e.value)


def _take(t, until, timeout_s=20.0):
    """take_newest() until ``until(arrival)`` (control datagrams count too) or the deadline."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        t.wait(0.05)
        got = t.take_newest()
        while t.control:
            c = t.control.popleft()
            if until(c):
                return c
        if got is not None and until(got):
            return got
    raise AssertionError(f"nothing arrived within {timeout_s} s: {t.stats()}")


@pytest.fixture
def pair():
    """A robot transport and two masters' transports on loopback, with a session between
    the robot and the first master."""
    robot = robot_transport("zenoh+tcp://127.0.0.1:0/t", KEY)
    masters = [master_transport(robot.url, "udp://127.0.0.1:0", KEY) for _ in range(2)]
    try:
        yield robot, masters
    finally:
        for t in (robot, *masters):
            t.close()


def _hello_welcome(robot, master):
    """The robot's arrival of one HELLO from ``master`` (HELLOs are repeated: those sent
    before the peers connect are lost, and later copies, or another master's, are passed
    over)."""
    hello = (P.Architecture.POSITION, 0.001, P.new_nonce(), 0.0, 0.0, 0, 1.0, 100, 10,
             P.NO_TERMS)
    end = time.monotonic() + 20
    while time.monotonic() < end:
        master.send(P.Kind.HELLO, hello)
        master.wait(0.1)
        robot.wait(0.1)
        robot.take_newest()
        while robot.control:
            arr = robot.control.popleft()
            if arr.datagram.kind == P.Kind.HELLO and arr.source == master.reply_key:
                return arr
    raise AssertionError(f"no HELLO from {master.reply_key} within 20 s: {robot.stats()}")


def test_a_session_over_zenoh_checks_every_datagram_as_udp_does(pair):
    robot, (master, _) = pair
    hello = _hello_welcome(robot, master)  # its source: the master's own reply key
    session, key = 7, b"k" * 32
    robot.set_session(session, key, hello.source)
    robot.send(P.Kind.WELCOME, (P.new_nonce(), 100), to=hello.source)
    welcome = _take(master, lambda a: a.datagram.kind == P.Kind.WELCOME)
    master.set_session(welcome.datagram.session, key, welcome.source)
    assert welcome.datagram.session == session
    master.send(P.Kind.COMMAND, (1.5, 0.0, 0))
    cmd = _take(robot, lambda a: a.datagram.kind == P.Kind.COMMAND)
    assert cmd.datagram.payload == (1.5, 0.0, 0) and cmd.arrival_s > 0
    # forged, replayed, oversized and unanswerable samples, put on the robot's key by hand
    pub = master.z.declare_publisher(robot.robot_key)
    good = P.pack(key, P.Kind.COMMAND, session, 100, 0.0, payload=(2.0, 0.0, 0))
    bad_tag = good[:-1] + bytes([good[-1] ^ 1])
    att = master.reply_key.encode()
    for data, a in ((bad_tag, att), (good, att), (good, att), (b"x" * 4096, att),
                    (good, b"nowhere")):
        pub.put(data, attachment=a)
    pub.undeclare()
    end = time.monotonic() + 20
    c = robot.counts
    while time.monotonic() < end and not (c["forged"] and c["replayed"] and c["oversized"]
                                          and c["foreign"]):
        robot.wait(0.05)
        robot.take_newest()
    assert (c["forged"], c["replayed"], c["oversized"], c["foreign"]) == (1, 1, 1, 1), c
    assert c["delivered"] == 2  # the first command and the genuine one of the flood


def test_a_second_master_is_answered_on_its_own_key_only(pair):
    robot, (first, second) = pair
    h1 = _hello_welcome(robot, first)
    robot.set_session(3, b"s" * 32, h1.source)
    h2 = _hello_welcome(robot, second)
    assert h2.source == second.reply_key != h1.source
    robot.send(P.Kind.REFUSE, "refused: a master is attached", to=h2.source)
    refuse = _take(second, lambda a: a.datagram.kind == P.Kind.REFUSE)
    assert "attached" in str(refuse.datagram.payload)
    time.sleep(0.3)
    first.take_newest()
    assert not any(a.datagram.kind == P.Kind.REFUSE for a in first.control)
    assert first.counts["received"] == 0  # nothing reached the attached master


def test_split_run_over_zenoh_completes_and_records_the_link(tmp_path):
    robot, addr = start_robot(tmp_path / "robot", listen="zenoh+tcp://127.0.0.1:0/test")
    assert addr.startswith("zenoh+tcp://127.0.0.1:") and addr.endswith("/test")
    # a loop that a bursty link cannot destabilise: this test is about the transport. On a
    # busy machine zenoh's receiving threads wait for the CPU and deliver the feedback in
    # bursts (link p99 4-7 ms beside two CPU-bound processes); the tracking loop with 20 ms
    # on top and the CDOB went to the soft limit 3 of 3 times there (3 of 3 completed over UDP)
    cmd = master_cmd(addr, tmp_path / "master", 1.5, "--set", "trajectory.kind=hold",
                     "--set", "link.round_trip.delay_s=0", "--set", "controller.kind=none")
    cmd[cmd.index("link.transport=udp")] = "link.transport=zenoh"
    m = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT)
    rc, out, err = finish(robot)
    assert m.returncode == 0, m.stdout + m.stderr
    assert rc == 0, out + err
    run = json.loads((tmp_path / "master" / "run.json").read_text())
    assert run["outcome"] == "completed" and run["arming"]["passed"]
    tr = run["link"]["transport"]
    assert tr["transport"] == "zenoh" and tr["delivered"] > 0 and tr["forged"] == 0
    assert run["link"]["link_rtt_median_s"] > 0.0
    rj = json.loads((tmp_path / "robot" / "robot.json").read_text())
    assert rj["outcome"] == "completed" and rj["link"]["transport"] == "zenoh"
    assert rj["master"].startswith("test/to-master/")


def test_a_robot_node_on_an_endpoint_in_use_is_refused_in_one_line(tmp_path):
    held = robot_transport("zenoh+tcp://127.0.0.1:0/t", b"")
    try:
        p = subprocess.run([str(Path(sys.executable).with_name("hil")), "robot",
                            "thesis2-smith-right-delay", "--listen", held.url, "--wait", "1"],
                           capture_output=True, text=True, timeout=TIMEOUT)
    finally:
        held.close()
    assert p.returncode == 2, p.stdout + p.stderr
    assert "Address already in use" in p.stderr and held.url in p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_without_eclipse_zenoh_the_config_says_what_to_install(monkeypatch):
    import importlib.util

    from hil.config import ConfigError, load_config
    from virtual_servo.testing import ROOT

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "zenoh" else real(name, *a))
    with pytest.raises(ConfigError) as e:
        load_config(ROOT / "configs/scenarios/thesis2-smith-right-delay.yaml",
                    ["clock=realtime", "link.transport=zenoh",
                     "link.robot=zenoh+tcp://127.0.0.1:7447"])
    assert "link.transport" in str(e.value) and "smith-hil[zenoh]" in str(e.value)


def test_the_attached_master_is_still_reached_after_many_refused_ones(pair):
    """The robot keeps a publisher for a few reply keys only (the oldest goes first). Masters
    refused before and after the attached one must not cost it its publisher (the cache once
    dropped the newest entry: the attached master's, when it came after three refusals), and
    it is still reached."""
    robot, (first, _) = pair
    others = [master_transport(robot.url, "udp://127.0.0.1:0", KEY) for _ in range(6)]
    try:
        for m in others[:3]:
            h = _hello_welcome(robot, m)
            robot.send(P.Kind.REFUSE, "refused: not yet", to=h.source)
        h1 = _hello_welcome(robot, first)
        robot.set_session(5, b"a" * 32, h1.source)
        robot.send(P.Kind.WELCOME, (P.new_nonce(), 100), to=h1.source)
        kept = robot._pubs[h1.source]
        for m in others[3:]:
            h = _hello_welcome(robot, m)
            robot.send(P.Kind.REFUSE, "refused: a master is attached", to=h.source)
        assert robot._pubs.get(h1.source) is kept  # never re-declared
        first.set_session(5, b"a" * 32, first.robot_key)
        robot.send(P.Kind.FEEDBACK, (0.0,) * 7 + (0,))
        fb = _take(first, lambda a: a.datagram.kind == P.Kind.FEEDBACK)
        assert fb.datagram.session == 5
    finally:
        for m in others:
            m.close()
