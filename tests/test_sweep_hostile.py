"""hil sweep under hostile input (issue 21): a damaged journal (results.csv) is refused in one
line and never cut beyond its half-written last line, a foreign file is refused before anything
is written to it; a --scheduler that is not a dask scheduler is refused in bounded time; the
command line's --set wins over the spec's set:; a killed sweep leaves no process behind."""
from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from hil.cli.main import main
from hil.sweep.engines import Inline
from hil.sweep.runner import run_sweep
from hil.sweep.spec import load_spec
from hil.sweep.table import TableMismatch, read_journal

TINY = """\
name: tiny
base: thesis4-cdob
set: {duration_s: 0.2}
grid:
  controller.kind: [cdob, none]
  seed: [0, 1]
"""


def spec_file(tmp_path, text=TINY):
    p = tmp_path / "spec.yaml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture(scope="module")
def journal(tmp_path_factory):
    """The bytes of a finished 4-point sweep's results.csv."""
    tmp = tmp_path_factory.mktemp("journal")
    run_sweep(load_spec(spec_file(tmp)), tmp / "out", Inline(), progress=False, plots=False)
    return (tmp / "out" / "results.csv").read_bytes()


def sweep_cli(capsys, tmp_path, *extra):
    code = main(["sweep", str(spec_file(tmp_path)), "--out", str(tmp_path / "out"),
                 "--workers", "0", "--quiet", "--no-plots", *extra])
    out, err = capsys.readouterr()
    return code, err + out


def test_non_utf8_bytes_mid_journal_are_refused_in_one_line(tmp_path, capsys, journal):
    """E2: 300 random bytes in the middle of the journal: exit 2 naming the file and line,
    no traceback, the journal untouched."""
    lines = journal.splitlines(keepends=True)
    damaged = b"".join(lines[:2]) + bytes(range(128, 256)) * 2 + bytes(44) + b"".join(lines[2:])
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(damaged)
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "results.csv" in err and "line 3" in err and "UTF-8" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert (tmp_path / "out" / "results.csv").read_bytes() == damaged


def test_a_row_with_the_wrong_field_count_is_refused(tmp_path, capsys, journal):
    lines = journal.splitlines(keepends=True)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(b"".join(lines[:2]) + b"1,2,3\n"
                                                   + b"".join(lines[2:]))
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "line 3" in err and "fields" in err and "Traceback" not in err, err


def test_a_cell_of_the_wrong_type_is_refused(tmp_path, capsys, journal):
    """A row whose point number is not a number: the Parquet copy refuses it (exit 2)."""
    lines = journal.splitlines(keepends=True)
    bad = b"x" + lines[1][lines[1].index(b","):]
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(lines[0] + bad + b"".join(lines[2:]))
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "results.csv" in err and "Traceback" not in err, err
    assert not (tmp_path / "out" / ".plan.tmp").exists()


def test_foreign_csv_without_final_newline_is_refused_untouched(tmp_path, capsys):
    """E3: a results.csv that is not a sweep's keeps its last line when refused."""
    (tmp_path / "out").mkdir()
    foreign = b"name,value\nalice,1\nbob,2"
    (tmp_path / "out" / "results.csv").write_bytes(foreign)
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "not a sweep's table" in err, err
    assert (tmp_path / "out" / "results.csv").read_bytes() == foreign


def test_all_nul_file_is_refused_untouched(tmp_path):
    """E3: an all-NUL results.csv is not a sweep's table; it is not wiped."""
    p = tmp_path / "results.csv"
    p.write_bytes(bytes(4096))
    with pytest.raises(TableMismatch):
        read_journal(p)
    assert p.read_bytes() == bytes(4096)


def test_a_long_nul_tail_is_cut_at_the_last_newline_only(tmp_path, journal):
    """E3: 1.1 MiB of NUL after the last row (a crash mid-write) is cut, every finished row
    kept (it was truncated to 0 bytes when the last 1 MiB held no newline)."""
    p = tmp_path / "results.csv"
    p.write_bytes(journal + bytes(1_100_000))
    header, done = read_journal(p)
    assert p.read_bytes() == journal
    assert header is not None and len(done) == journal.count(b"\n") - 1


def test_a_resume_after_a_nul_tail_runs_nothing_again(tmp_path, capsys, journal):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.csv").write_bytes(journal + bytes(1_100_000))
    code, text = sweep_cli(capsys, tmp_path)
    assert code == 0 and "0 run, 4 done before" in text, text
    assert (tmp_path / "out" / "results.csv").read_bytes() == journal


def test_header_without_newline_is_a_journal_with_no_rows(tmp_path, journal):
    p = tmp_path / "results.csv"
    p.write_bytes(journal.splitlines()[0])
    header, done = read_journal(p)
    assert (header, done) == (None, set()) and p.read_bytes() == b""


# -- --scheduler at something that is not a dask scheduler ----------------------------------

HIL = [str(Path(sys.executable).with_name("hil"))]


@contextlib.contextmanager
def mute_listener(greeting: bytes = b""):
    """A loopback TCP server that accepts every connection, sends ``greeting`` (the hub sends
    ``< hi >``) and then says nothing: the port."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    conns: list = []
    stop = threading.Event()

    def serve():
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except OSError:
                continue
            if greeting:
                c.sendall(greeting)
            conns.append(c)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        t.join(5)
        for c in conns:
            c.close()
        srv.close()


def run_hil(tmp_path, *argv, timeout=50, interrupt_after=None):
    """``hil ARGV`` in a subprocess: (exit code, stderr); None for the code when it did not end
    within ``timeout`` s (SIGINT after ``interrupt_after`` s when given)."""
    proc = subprocess.Popen([*HIL, *argv], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, errors="replace")
    try:
        if interrupt_after is not None:
            try:
                proc.wait(interrupt_after)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=timeout)
        return proc.returncode, err
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        return None, err


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:abc", "inproc://x", "tcp://:8786",
                                     "tcp://127.0.0.1:99999"])
def test_a_malformed_scheduler_address_is_one_line_and_ends(tmp_path, address):
    """E4: the one-line error, then no 60 s wait and no 'Exception ignored' traceback of a
    half-made client."""
    pytest.importorskip("distributed")
    code, err = run_hil(tmp_path, "sweep", str(spec_file(tmp_path)), "--scheduler", address,
                        "--quiet", "--out", str(tmp_path / "out"))
    assert code == 2, (code, err)
    assert "Traceback" not in err and "Exception ignored" not in err, err
    assert len(err.strip().splitlines()) == 1 and "--scheduler" in err, err


@pytest.mark.parametrize("greeting", [b"", b"< hi >"])
def test_a_scheduler_address_that_does_not_speak_dask_is_refused_in_bounded_time(greeting):
    """E5: a loopback service that accepts and then says nothing (or greets like the hub):
    refused after the timeout, not a hang (the engine built in a subprocess with a 2 s
    timeout, given 60 s)."""
    pytest.importorskip("distributed")
    with mute_listener(greeting) as port:
        code = ("from hil.sweep.engines import DaskCluster\n"
                "try:\n"
                f"    DaskCluster('tcp://127.0.0.1:{port}', timeout_s=2.0)\n"
                "except TimeoutError as exc:\n"
                "    print('refused:', exc)\n")
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=60)
    assert r.returncode == 0 and "refused:" in r.stdout, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "Exception ignored" not in r.stderr, r.stderr


def test_sigint_while_waiting_for_a_mute_scheduler_ends_the_process(tmp_path):
    """E5: SIGINT while the sweep waits on a service that does not answer: "interrupted" and the
    process ends (it lived on)."""
    pytest.importorskip("distributed")
    with mute_listener(b"< hi >") as port:
        code, err = run_hil(tmp_path, "sweep", str(spec_file(tmp_path)), "--scheduler",
                            f"tcp://127.0.0.1:{port}", "--quiet", "--out", str(tmp_path / "o"),
                            timeout=40, interrupt_after=5)
    assert code is not None, f"still running 40 s after SIGINT: {err}"
    assert code != 0 and "Traceback" not in err and "Exception ignored" not in err, err


# -- the command line over the spec ---------------------------------------------------------

def test_command_line_set_wins_over_the_specs_set(tmp_path, capsys):
    """E10: --set duration_s=0.3 over a spec whose set: has duration_s 0.2 (it was ignored)."""
    code, text = sweep_cli(capsys, tmp_path, "--set", "duration_s=0.3", "--record")
    assert code == 0, text
    runs = [json.loads(p.read_text()) for p in (tmp_path / "out" / "points").glob("*/run.json")]
    assert len(runs) == 4 and {r["config"]["duration_s"] for r in runs} == {0.3}


def test_command_line_set_below_a_specs_set_key_wins(tmp_path, capsys):
    """--set link.round_trip.delay_s=0.15 over a spec whose set: gives the whole link.round_trip."""
    spec = TINY.replace("set: {duration_s: 0.2}", "set: {duration_s: 0.2, link.round_trip: "
                        "{kind: constant, delay_s: 0.1}}")
    code = main(["sweep", str(spec_file(tmp_path, spec)), "--out", str(tmp_path / "out"),
                 "--workers", "0", "--quiet", "--no-plots", "--record",
                 "--set", "link.round_trip.delay_s=0.15"])
    assert code == 0, capsys.readouterr().err
    runs = [json.loads(p.read_text()) for p in (tmp_path / "out" / "points").glob("*/run.json")]
    assert len(runs) == 4
    assert {r["config"]["link"]["round_trip"]["delay_s"] for r in runs} == {0.15}


# -- a killed sweep leaves no process behind ------------------------------------------------

def _children() -> dict[int, int]:
    """pid -> parent pid of every process (a zombie counts as gone)."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rpartition(")")[2].split()
            if fields[0] != "Z":
                out[int(d.name)] = int(fields[1])
    return out


def _descendants(pid: int) -> set[int]:
    procs, found, todo = _children(), set(), [pid]
    while todo:
        p = todo.pop()
        for child, parent in procs.items():
            if parent == p and child not in found:
                found.add(child)
                todo.append(child)
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_sigkill_of_the_sweep_ends_its_workers_forkserver_and_tracker(tmp_path):
    """After SIGKILL of hil sweep its forkserver, resource tracker and workers end (they lived
    on: each worker holds the forkserver's and the tracker's pipes open)."""
    # long enough that no host finishes it before the kill (80 points of 0.2 s took 1 s on a
    # fast one, between two polls); it is killed after its first point, so its length costs nothing
    many = TINY.replace("duration_s: 0.2", "duration_s: 2.0").replace(
        "seed: [0, 1]", "seed: [" + ", ".join(map(str, range(500))) + "]")
    proc = subprocess.Popen([*HIL, "sweep", str(spec_file(tmp_path, many)), "--out",
                             str(tmp_path / "out"), "--workers", "2", "--quiet", "--no-plots"],
                            cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    left: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        journal = tmp_path / "out" / "results.csv"
        while time.monotonic() < deadline and proc.poll() is None and not (
                journal.exists() and journal.read_bytes().count(b"\n") >= 2):
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        # tracker, forkserver, workers: on a busy host the family may still be forming
        family = _descendants(proc.pid)
        while len(family) < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            family |= _descendants(proc.pid)
        assert len(family) >= 3, f"the sweep's process family: {sorted(family)}"
        proc.kill()
        proc.wait(30)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            left = family & set(_children())
            if not left:
                break
            time.sleep(0.5)
        assert not left, f"still running 60 s after SIGKILL: {sorted(left)}"
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in left:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


# -- nits: the journal gone, too many workers, a planted symlink, a silent plan --------------

def test_resume_with_the_journal_gone_but_the_parquet_there_is_refused(tmp_path, capsys):
    """results.csv deleted, results.parquet kept: refused with a word (it reran everything)."""
    code, text = sweep_cli(capsys, tmp_path)
    assert code == 0, text
    (tmp_path / "out" / "results.csv").unlink()
    parquet = (tmp_path / "out" / "results.parquet").read_bytes()
    code, err = sweep_cli(capsys, tmp_path)
    assert code == 2 and "results.csv" in err and "--fresh" in err, err
    assert (tmp_path / "out" / "results.parquet").read_bytes() == parquet
    code, text = sweep_cli(capsys, tmp_path, "--fresh")
    assert code == 0 and "4 run" in text, text


def test_more_workers_than_the_machine_can_use_are_refused(tmp_path, capsys):
    from hil.sweep.engines import default_workers

    code, err = sweep_cli(capsys, tmp_path, "--workers", str(4 * default_workers() + 1))
    assert code == 2 and "--workers" in err and "cores" in err, err


def test_a_symlinked_parquet_tmp_is_not_followed(tmp_path, capsys):
    """results.parquet.tmp planted as a symlink to a file outside --out: the file is left
    alone (it was written through the link)."""
    outside = tmp_path / "victim.txt"
    outside.write_text("precious\n")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "results.parquet.tmp").symlink_to(outside)
    code, text = sweep_cli(capsys, tmp_path)
    assert code == 0, text
    assert outside.read_text() == "precious\n"
    assert not (tmp_path / "out" / "results.parquet").is_symlink()


def test_the_plan_phase_reports_progress(tmp_path, capsys):
    """A long plan says on stderr how far it got (a 10^6-point sweep checked points for 20
    minutes in silence); here every plan line is forced by a zero interval."""
    import hil.sweep.runner as runner

    spec = load_spec(spec_file(tmp_path))
    bar = runner.Progress(spec.name, spec.n_points, 0, True)
    bar.last = -1e9
    runner.plan(spec, runner.check_axes(spec, ('clock="lockstep"',)), set(),
                tmp_path / "plan", Inline(), progress=bar)
    err = capsys.readouterr().err
    assert f"checked {spec.n_points}/{spec.n_points} points" in err, err


def test_a_blank_line_in_the_journal_is_skipped(tmp_path, journal):
    p = tmp_path / "results.csv"
    lines = journal.splitlines(keepends=True)
    p.write_bytes(b"".join(lines[:2]) + b"\n" + b"".join(lines[2:]))
    header, done = read_journal(p)
    assert len(done) == len(lines) - 1
