"""hil run --live: a client speaking the Foxglove WebSocket protocol (the SDK's subprotocol
foxglove.sdk.v1: serverInfo, advertise, subscribe, binary message data) follows a live
session on loopback; the values it decodes are the recording's. Bad input (a port in use, a
non-loopback address without the flag) is exit 2 in one line; a client that closes mid-run
and one that stops reading leave the session as it would be without them."""
from __future__ import annotations

import asyncio
import csv
import json
import socket
import struct
import subprocess
import sys

import pytest

from hil.cli.main import main

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

#: the subprotocol this SDK version speaks (the Foxglove WebSocket protocol, as the app now
#: names it; earlier servers said foxglove.websocket.v1)
SUBPROTOCOL = "foxglove.sdk.v1"
SCENARIO = "thesis7-self-correcting-sine"
pytestmark = pytest.mark.slow


def start(tmp_path, *extra, duration=4.0):
    """A real-time session with --live in its own process; (process, ws URL, out dir)."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli.main", "run", SCENARIO, "--realtime", "--quiet",
         "--no-plots", "--out", str(out), "--set", f"duration_s={duration}", "--live", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("live view: ws://127.0.0.1:"), (line, proc.stderr.read())
    return proc, line.split()[2], out


def finish(proc, out_dir, timeout=120):
    """The process's exit; its run.json. The exit code is the one the outcome always gives
    (on a busy host a real-time run can miss enough cycles to end in a safety stop: that is
    the session's own behaviour, with or without a view), and the recording is complete."""
    _, err = proc.communicate(timeout=timeout)
    meta = json.loads((out_dir / "run.json").read_text())
    assert meta["outcome"] in ("completed", "safety_stop"), (meta["stop_reason"], err)
    assert proc.returncode == {"completed": 0, "safety_stop": 3}[meta["outcome"]], err
    with open(out_dir / "samples.csv", "rb") as fh:
        assert sum(1 for _ in fh) - 1 == meta["cycles"]
    assert "Traceback" not in err and meta["live"]["errors"] == 0
    return meta


async def connect(url, **kw):
    ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], **kw)
    assert ws.subprotocol == SUBPROTOCOL
    return ws


async def advertised(ws, timeout=30.0):
    """serverInfo, then the advertised channels: {id: channel}."""
    info = json.loads(await asyncio.wait_for(ws.recv(), timeout))
    assert info["op"] == "serverInfo"
    channels = {}
    while {"/samples", "/estimator", "/status", "/events"} - {c["topic"] for c in
                                                              channels.values()}:
        msg = json.loads(await asyncio.wait_for(ws.recv(), timeout))
        if msg["op"] == "advertise":
            channels.update({c["id"]: c for c in msg["channels"]})
    return channels


async def subscribe_all(ws, channels):
    subs = {i + 1: cid for i, cid in enumerate(channels)}
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": sid, "channelId": cid} for sid, cid in subs.items()]}))
    return subs


def decode(frame):
    """A binary message data frame: (subscription id, log time [ns], JSON message)."""
    assert frame[0] == 0x01
    sid, log_time = struct.unpack_from("<IQ", frame, 1)
    return sid, log_time, json.loads(frame[13:])


def read_csv(path):
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r)
        return {round(float(row[0]) * 1e3): dict(zip(header, row)) for row in r}


def test_live_client_decodes_the_recording(tmp_path):
    proc, url, out = start(tmp_path)

    async def client():
        ws = await connect(url)
        channels = await advertised(ws)
        for c in channels.values():
            assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
            assert "properties" in json.loads(c["schema"])
        subs = await subscribe_all(ws, channels)
        got = []
        try:
            while True:
                frame = await asyncio.wait_for(ws.recv(), 60)
                if isinstance(frame, bytes):
                    sid, ns, msg = decode(frame)
                    got.append((channels[subs[sid]]["topic"], ns, msg))
        except websockets.ConnectionClosed:
            pass
        return got

    got = asyncio.run(client())
    meta = finish(proc, out)
    rows = read_csv(out / "samples.csv")
    rows_diag = read_csv(out / "diagnostics.csv")
    by_topic: dict = {}
    for topic, ns, msg in got:
        by_topic.setdefault(topic, []).append((ns, msg))
    assert {"/samples", "/estimator", "/status"} <= set(by_topic), set(by_topic)
    for topic in ("/samples", "/estimator", "/status"):
        for ns, msg in by_topic[topic]:
            k = round(msg["t"] * 1e3)
            assert ns == round(msg["t"] * 1e9)
            row = dict(rows[k], **rows_diag[k])
            for name, value in msg.items():
                want = row[name]
                assert (value is None) if want == "" else value == float(want), (topic, name, k)
    ks = [round(m["t"] * 1e3) for _, m in by_topic["/samples"]]
    assert ks == sorted(ks) and len(ks) <= 4.0 * 50 + 1  # decimated to 50 Hz of session time
    live = meta["live"]
    assert live["rows_published"] >= len(by_topic["/samples"]) > 0
    assert live["errors"] == 0
    events = [m for _, m in by_topic.get("/events", [])]
    if events:  # the stop event comes just before the server closes
        assert events[-1]["event"] == "stop" and events[-1]["outcome"] == meta["outcome"]


def test_client_closing_mid_run_and_slow_client_leave_the_session_alone(tmp_path):
    proc, url, out = start(tmp_path, "--live-rate", "1000", duration=5.0)

    async def closing():
        ws = await connect(url)
        subs = await subscribe_all(ws, await advertised(ws))
        n = 0
        while n < 5:
            if isinstance(await asyncio.wait_for(ws.recv(), 60), bytes):
                n += 1
        await ws.close()
        return subs

    async def slow():
        # a receive buffer of a few KiB and a queue of one message: it stops reading
        host, port = url[len("ws://"):].rsplit(":", 1)
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect((host, int(port)))
        ws = await connect(url, sock=sock, max_queue=1)
        await subscribe_all(ws, await advertised(ws))
        while proc.poll() is None:
            await asyncio.sleep(0.2)
        try:
            await ws.close()
        except Exception:  # noqa: BLE001 (the server is gone)
            pass

    async def both():
        await asyncio.gather(closing(), slow())

    asyncio.run(both())
    meta = finish(proc, out)
    assert meta["cycles"] == 5000 or meta["outcome"] == "safety_stop"


def test_port_in_use_and_remote_address_are_bad_input(tmp_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        code = main(["run", SCENARIO, "--out", str(tmp_path / "a"), "--no-plots", "--quiet",
                     "--set", "duration_s=0.2", "--live", f"127.0.0.1:{port}"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot listen there" in err and len(err.strip().splitlines()) == 1
    for addr in ("0.0.0.0", "192.0.2.1:8765"):
        code = main(["run", SCENARIO, "--out", str(tmp_path / "b"), "--no-plots", "--quiet",
                     "--set", "duration_s=0.2", "--live", addr])
        err = capsys.readouterr().err
        assert code == 2 and "not a loopback address" in err and "--live-allow-remote" in err
        assert len(err.strip().splitlines()) == 1
    for bad in (["--live", "127.0.0.1:99999"], ["--live", "--live-rate", "0"],
                ["--live-rate", "10"]):
        code = main(["run", SCENARIO, "--out", str(tmp_path / "c"), "--no-plots", "--quiet",
                     "--set", "duration_s=0.2", *bad])
        err = capsys.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1, (bad, err)
    assert not (tmp_path / "b" / "run.json").exists()  # refused before anything ran


def test_lockstep_with_live_records_as_without(tmp_path, capsys):
    """The view only reads the rows: the recording is the one made without it."""
    for name, extra in (("plain", []), ("live", ["--live"])):
        assert main(["run", SCENARIO, "--out", str(tmp_path / name), "--no-plots", "--quiet",
                     "--set", "duration_s=2", *extra]) == 0
    assert (tmp_path / "plain" / "samples.csv").read_bytes() == (
        tmp_path / "live" / "samples.csv").read_bytes()
    live = json.loads((tmp_path / "live" / "run.json").read_text())["live"]
    assert live["rows_offered"] == 100  # 2 s at 50 Hz of session time
    assert live["rows_offered"] == (live["rows_published"] + live["rows_without_client"]
                                    + live["dropped_queue_full"] + live["dropped_behind"])


def test_bilateral_run_takes_the_live_view(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["run", "bilateral8-force-self-correcting", "--out", str(out), "--no-plots",
                 "--quiet", "--set", "duration_s=2", "--live"]) == 0
    assert capsys.readouterr().out.startswith("live view: ws://127.0.0.1:")
    live = json.loads((out / "run.json").read_text())["live"]
    assert live["rows_offered"] == 100 and live["errors"] == 0
    assert live["rows_offered"] == (live["rows_published"] + live["rows_without_client"]
                                    + live["dropped_queue_full"] + live["dropped_behind"])
