"""The cost of following a session and of recording it as MCAP, ratios measured in one run.

1. Live view in real time: the same real-time session (direct plant, 1 kHz) with and
   without ``--live`` (a Foxglove WebSocket client in another process subscribed to every
   channel), alternated ``--repeats`` times; lateness p99 of each run from its run.json, the
   ratio of the medians. Target: within 1.2x (on an idle machine).
2. Live view in lockstep: the session's wall time with and without the view (client
   subscribed), alternated; ratio of the medians. Target: within 1.1x.
3. MCAP memory: peak RSS of a lockstep session of ``--short`` and ``--long`` simulated seconds
   recording MCAP, each in a fresh process (bench/memory.py's child). Target: within 20 %.
4. MCAP size: samples.mcap against samples.parquet of the same session. Target: within 1.5x.

    python bench/observability.py [--rt-seconds 20] [--lockstep-seconds 120] [--repeats 3]
                                  [--short 1200] [--long 4800] [--skip-memory]
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time

from _common import ROOT, scenario_path, table, verdict

sys.path.insert(0, f"{ROOT}/bench")
from memory import peak_rss_mib

SCENARIO = "thesis7-self-correcting-sine"

CLIENT = r"""
import asyncio, json, sys, time, websockets
async def main(url):
    n = 0
    deadline = time.monotonic() + 120
    while True:  # started before the session: connect as soon as its server listens
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.02)
    try:
        async with ws:
            subs = []
            async for frame in ws:
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") == "advertise":
                        subs = [{"id": 100 + c["id"], "channelId": c["id"]} for c in msg["channels"]]
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    n += 1
    except websockets.ConnectionClosed:
        pass
    print(n)
asyncio.run(main(sys.argv[1]))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hil_run(out: str, extra: list[str], live: bool) -> dict:
    """``hil run`` in a subprocess; with ``live``, ``--live`` and a client in a process of its
    own, started first (so that it is subscribed from the session's first cycles), that
    subscribes to every channel and reads every frame. Returns the run's run.json."""
    cmd = [sys.executable, "-m", "hil.cli.main", "run", SCENARIO, "--out", out, "--force",
           "--quiet", "--no-plots", *extra]
    client = None
    if live:
        port = free_port()
        cmd += ["--live", f"127.0.0.1:{port}"]
        client = subprocess.Popen([sys.executable, "-c", CLIENT, f"ws://127.0.0.1:{port}"],
                                  stdout=subprocess.PIPE, text=True)
        time.sleep(1.0)  # its imports done: it is polling for the port
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=ROOT)
    proc.communicate()
    if client is not None:
        client.communicate(timeout=60)
    with open(os.path.join(out, "run.json")) as fh:
        return json.load(fh)


def realtime(seconds: float, repeats: int, tmp: str) -> tuple[list, list, list]:
    base, live, counts = [], [], []
    # as bench/realtime_session.py runs it: the echo measures the round trip exactly across
    # the host's stalls, the drift correction removes the offset a stall leaves
    extra = ["--realtime", "--set", f"duration_s={seconds}", "--set",
             "controller.delay_source=fused", "--set", "controller.drift_cutoff_rad_s=1.0"]
    # the live run first: the client takes a moment to connect; it would wait otherwise
    for i in range(repeats):
        for on in (True, False):
            meta = hil_run(os.path.join(tmp, f"rt-{on}-{i}"), extra, on)
            t = meta["timing"]
            (live if on else base).append((t["lateness_p99_s"], t["missed_cycles"],
                                           f"{meta['outcome']}@{meta['cycles']}"))
            if on:
                counts.append(meta["live"])
    return base, live, counts


def lockstep(seconds: float, repeats: int, tmp: str) -> tuple[list, list]:
    base, live = [], []
    extra = ["--set", f"duration_s={seconds}"]
    for i in range(repeats):
        for on in (False, True):
            meta = hil_run(os.path.join(tmp, f"ls-{on}-{i}"), extra, on)
            (live if on else base).append(meta["metrics"]["wall_s"])
    return base, live


def lockstep_inprocess(seconds: float, repeats: int) -> tuple[list, list]:
    """The loop's own cost: the same lockstep session in this process, with and without a
    LiveView (no client: nothing encoded, the rows still offered and taken), alternated."""
    from hil.config import load_config
    from hil.outputs.live import LiveView, parse_address
    from hil.session import Session

    cfg = load_config(scenario_path(SCENARIO), [f"duration_s={seconds}",
                                                "recording.plots=false"])
    base, live = [], []
    for _ in range(repeats):
        for on in (False, True):
            with tempfile.TemporaryDirectory() as d:
                view = LiveView(parse_address(None)) if on else None
                try:
                    res = Session(cfg, out_dir=d, live=view).run()
                finally:
                    if view is not None:
                        view.close()
                (live if on else base).append(res.summary["metrics"]["wall_s"])
    return base, live


def realtime_mcap(seconds: float, repeats: int, tmp: str) -> tuple[list, list]:
    """Real-time lateness p99 recording CSV against recording MCAP (no live view), alternated."""
    out: dict[str, list] = {"csv": [], "mcap": []}
    for i in range(repeats):
        for fmt in ("csv", "mcap"):
            meta = hil_run(os.path.join(tmp, f"rtm-{fmt}-{i}"), [
                "--realtime", "--set", f"duration_s={seconds}", "--set",
                f"recording.format={fmt}", "--set", "controller.delay_source=fused", "--set",
                "controller.drift_cutoff_rad_s=1.0"], False)
            out[fmt].append((meta["timing"]["lateness_p99_s"], meta["timing"]["missed_cycles"]))
    return out["csv"], out["mcap"]


def sizes(seconds: float, tmp: str) -> tuple[int, int, float, float]:
    out = {}
    for fmt in ("parquet", "mcap"):
        d = os.path.join(tmp, f"size-{fmt}")
        t0 = time.perf_counter()
        meta = hil_run(d, ["--set", f"duration_s={seconds}", "--set",
                           f"recording.format={fmt}"], False)
        out[fmt] = (os.path.getsize(os.path.join(d, f"samples.{fmt}")),
                    meta["metrics"]["wall_s"], time.perf_counter() - t0)
    return out["parquet"][0], out["mcap"][0], out["parquet"][1], out["mcap"][1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rt-seconds", type=float, default=20.0)
    ap.add_argument("--lockstep-seconds", type=float, default=120.0)
    ap.add_argument("--size-seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--short", type=float, default=1200.0)
    ap.add_argument("--long", type=float, default=4800.0)
    ap.add_argument("--skip-memory", action="store_true")
    ap.add_argument("--only-rt-mcap", action="store_true",
                    help="only the real-time CSV against MCAP recording comparison")
    args = ap.parse_args(argv)
    rows = []
    ok_all = True
    if args.only_rt_mcap:
        with tempfile.TemporaryDirectory() as tmp:
            c, m = realtime_mcap(args.rt_seconds, args.repeats, tmp)
        for name, runs in (("csv", c), ("mcap", m)):
            rows.append([f"real time {args.rt_seconds:g} s recording {name}: lateness p99",
                         " ".join(f"{p * 1e6:.0f}us" for p, _ in runs),
                         "missed " + " ".join(str(n) for _, n in runs), ""])
        rows.append(["  p99 ratio mcap / csv (medians)",
                     f"{statistics.median(p for p, _ in m) / statistics.median(p for p, _ in c):.2f}",
                     "(no target)", ""])
        print(table(rows, ["measure", "value", "other", ""]))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        base, live, counts = realtime(args.rt_seconds, args.repeats, tmp)
        b = statistics.median(p for p, _, _ in base)
        lv = statistics.median(p for p, _, _ in live)
        ok = lv / b <= 1.2
        ok_all &= ok
        for name, runs in (("without live", base), ("with live", live)):
            rows.append([f"real time {args.rt_seconds:g} s, {name}: lateness p99 (each run)",
                         " ".join(f"{p * 1e6:.0f}us" for p, _, _ in runs),
                         "missed " + " ".join(str(m) for _, m, _ in runs), ""])
            rows.append(["  outcome@cycles (each run)", " ".join(o for _, _, o in runs), "", ""])
        rows.append(["  p99 ratio (median with / median without)", f"{lv / b:.2f}", "<= 1.2",
                     verdict(ok)])
        pub = [c["rows_published"] for c in counts]
        drop = [c["dropped_queue_full"] + c["dropped_behind"] for c in counts]
        rows.append(["  live rows published / dropped (each run)",
                     " ".join(map(str, pub)), " ".join(map(str, drop)), ""])
        lb, ll = lockstep(args.lockstep_seconds, args.repeats, tmp)
        ratio = statistics.median(ll) / statistics.median(lb)
        ok = ratio <= 1.1
        ok_all &= ok
        rows.append([f"lockstep {args.lockstep_seconds:g} s wall without / with live+client",
                     " ".join(f"{w:.2f}" for w in lb), " ".join(f"{w:.2f}" for w in ll), ""])
        rows.append(["  speed ratio (median wall with / without)", f"{ratio:.3f}", "<= 1.1",
                     verdict(ok)])
        ib, il = lockstep_inprocess(args.lockstep_seconds, args.repeats + 2)
        ratio = statistics.median(il) / statistics.median(ib)
        rows.append([f"lockstep {args.lockstep_seconds:g} s in-process without / with view, "
                     f"no client", " ".join(f"{w:.2f}" for w in ib),
                     " ".join(f"{w:.2f}" for w in il), ""])
        rows.append(["  speed ratio, the loop's own cost", f"{ratio:.3f}", "<= 1.1",
                     verdict(ratio <= 1.1)])
        pq_size, mc_size, pq_wall, mc_wall = sizes(args.size_seconds, tmp)
        ok = mc_size / pq_size <= 1.5
        ok_all &= ok
        rows.append([f"{args.size_seconds:g} s recording: parquet / mcap bytes",
                     f"{pq_size}", f"{mc_size}", ""])
        rows.append(["  size ratio mcap / parquet", f"{mc_size / pq_size:.2f}", "<= 1.5",
                     verdict(ok)])
        rows.append(["  session wall parquet / mcap [s]", f"{pq_wall:.2f}", f"{mc_wall:.2f}",
                     ""])
    if not args.skip_memory:
        path = scenario_path(SCENARIO)
        a, _ = peak_rss_mib(path, args.short, "mcap")
        b2, _ = peak_rss_mib(path, args.long, "mcap")
        ok = b2 / a < 1.2
        ok_all &= ok
        rows.append([f"mcap peak RSS {args.short:g} s / {args.long:g} s", f"{a:.0f} MiB",
                     f"{b2:.0f} MiB", ""])
        rows.append(["  memory ratio long / short", f"{b2 / a:.3f}", "< 1.2", verdict(ok)])
    print(table(rows, ["measure", "value", "other / target", ""]))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
