"""Hostile and out-of-range input to the config layer: each is refused with a message naming the
file, line and key (ConfigError; exit code 2 from the CLI), never a traceback, a hang or a giant
allocation. One section per filed defect (D3 ... D17)."""
import os
import textwrap
import threading

import numpy as np
import pytest

from hil import config as config_mod
from hil.cli.main import main
from hil.config import (
    ConfigError,
    load_config,
    memory_budget,
    memory_estimate,
    read_trace,
    reference_bounds,
)
from hil.scenarios import list_scenarios
from hil.yamlsource import MAX_FILE_BYTES, MAX_NODES

T2 = "thesis2-smith-right-delay"
T7 = "thesis7-self-correcting-sine"


def err(source, overrides=()):
    with pytest.raises(ConfigError) as exc:
        load_config(source, list(overrides))
    assert "Traceback" not in str(exc.value)
    return exc.value


def set_err(override, scenario=T2):
    from hil.scenarios import resolve

    e = err(resolve(scenario), [override])
    assert str(e).startswith("--set"), str(e)
    return e


def cli(capsys, *argv):
    code = main(list(argv))
    out, error = capsys.readouterr()
    assert "Traceback" not in error and "internal error" not in error, error
    return code, out, error


# --------------------------------------------------------------------------------------------
# D3: the reference must stay inside the soft limits; its frequency below Nyquist
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("override, key", [
    ("trajectory.amplitude_m=1e308", "trajectory.amplitude_m"),
    ("trajectory.amplitude_m=-0.06", "trajectory.amplitude_m"),
    ("trajectory.offset_m=0.2", "trajectory.offset_m"),
])
def test_reference_outside_soft_limits(override, key):
    e = set_err(override)
    assert e.key == key and "soft limits" in str(e), str(e)


def test_reference_frequency_above_nyquist():
    e = set_err("trajectory.frequency_hz=1e308")
    assert e.key == "trajectory.frequency_hz" and "Nyquist" in str(e)
    e = set_err("trajectory.frequency_hz=500")  # 1 ms: Nyquist 500 Hz
    assert e.key == "trajectory.frequency_hz" and "500 Hz" in str(e)


def test_reference_blames_the_limit_a_set_moved(write_file):
    path = write_file("r.yaml", "trajectory: {kind: sine, amplitude_m: 0.02}\n")
    e = err(path, ["safety.max_position_m=0.01"])
    assert e.key == "safety.max_position_m" and str(e).startswith("--set"), str(e)


def test_reference_file_line_named(write_file):
    path = write_file("r.yaml", "name: r\ntrajectory:\n  kind: step\n  amplitude_m: 0.3\n")
    e = err(path)
    assert e.key == "trajectory.amplitude_m" and f"{path}:4" in str(e), str(e)


def test_reference_bounds_over_the_run_only(write_file):
    # a slow sine of a large amplitude that the run is too short to reach the limits with
    path = write_file("slow.yaml", """
        duration_s: 1.0
        trajectory: {kind: sine, amplitude_m: 0.2, frequency_hz: 0.01}
        """)
    assert load_config(path).trajectory.amplitude_m == 0.2
    tr = load_config(path).trajectory
    lo, hi = reference_bounds(tr, 0.999)
    assert lo == 0.0 and 0.0125 < hi < 0.0126  # 0.2 sin(2 pi 0.01 0.999)
    # a step after the end of the run never happens
    step = write_file("step.yaml", "duration_s: 1\ntrajectory: {kind: step, amplitude_m: 0.5, "
                                   "step_time_s: 2}\n")
    load_config(step)
    # sine_then_hold: held at the value it reached
    hold = dataclass_replace(tr, kind="sine_then_hold", hold_after_s=10.0, frequency_hz=0.25,
                             amplitude_m=0.01)
    assert reference_bounds(hold, 100.0) == pytest.approx((-0.01, 0.01))
    hold = dataclass_replace(hold, hold_after_s=1.0)  # sin reaches 1 at t = 1 s exactly
    assert reference_bounds(hold, 100.0) == pytest.approx((0.0, 0.01))


def dataclass_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def test_sine_delay_frequency_above_nyquist():
    e = set_err("link.round_trip={kind: sine, offset_s: 0.2, amplitude_s: 0.05, "
                "frequency_hz: 1e308}")
    assert e.key.startswith("link.round_trip") and "Nyquist" in str(e)


# --------------------------------------------------------------------------------------------
# D4: name is a plain file-name component
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["../../elsewhere", "/tmp/abs", "a/b", "..", "", "x" * 101,
                                  "a\\b", "nul\x00", "sp ace", "v..2", "'..'"])
def test_bad_names(name):
    e = set_err(f"name={name!r}" if name else "name=")
    assert e.key == "name" and "plain file name" in str(e), str(e)


@pytest.mark.parametrize("name", ["thesis7-self-correcting-sine", "a.b_c+d", "X1", "x" * 100])
def test_good_names(name):
    assert load_config({"name": name}).name == name


def test_name_error_names_file_line(write_file):
    path = write_file("n.yaml", "duration_s: 1\nname: ../up\n")
    e = err(path)
    assert f"{path}:2: name:" in str(e)


# --------------------------------------------------------------------------------------------
# D5: drive.port may not be a pyserial URL that writes files, unless opted in
# --------------------------------------------------------------------------------------------


def serial(port, **extra):
    return {"drive": {"kind": "serial", "port": port, **extra}}


@pytest.mark.parametrize("port", ["spy://loop://?file=/tmp/victim", "spy://loop://",
                                  "alt:///dev/ttyS0?class=PosixPollSerial", "nosuch://x",
                                  "socket://127.0.0.1:1?file=/tmp/victim",
                                  "rfc2217://h:1?logging=debug&file=/tmp/x", ""])
def test_port_refused(port):
    e = err(serial(port))
    assert e.key == "drive.port", str(e)


def test_port_regular_file_refused(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    e = err(serial(str(victim)))
    assert e.key == "drive.port" and "regular file" in str(e)
    assert victim.read_text() == "precious\n"


@pytest.mark.parametrize("port", ["/dev/ttyUSB0", "/dev/pts/7", "pty", "loop://",
                                  "socket://127.0.0.1:29540", "rfc2217://127.0.0.1:2217",
                                  "socket://127.0.0.1:1?logging=debug", "hwgrep://USB.*"])
def test_port_allowed(port):
    assert load_config(serial(port)).drive.port == port


def test_port_opt_in(tmp_path):
    url = f"spy://loop://?file={tmp_path / 'spy.txt'}"
    cfg = load_config(serial(url, allow_url_handlers=["spy"]))
    assert cfg.drive.allow_url_handlers == ("spy",)
    e = err(serial("loop://", allow_url_handlers=["Spy!"]))
    assert e.key == "drive.allow_url_handlers[0]"
    e = err(serial("loop://", allow_url_handlers="spy"))
    assert e.key == "drive.allow_url_handlers" and "list" in str(e)


def test_serial_bus_channel_checked():
    e = err({"drive": {"kind": "canopen", "bus": {"interface": "slcan",
                                                   "channel": "spy://loop://?file=/tmp/x"}}})
    assert e.key == "drive.bus.channel", str(e)


def test_port_error_cli(capsys, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    code, _, error = cli(capsys, "check", T7, "--drive", _drive("virtual-servo-tcp.yaml"),
                         "--set", f"drive.port=spy://loop://?file={victim}")
    assert code == 2 and "--set: drive.port:" in error and "allow_url_handlers" in error
    assert victim.read_text() == "precious\n"


def _drive(name):
    from hil.scenarios import configs_dir

    return str(configs_dir() / "drives" / name)


# --------------------------------------------------------------------------------------------
# D6: alias bombs, recursion, depth, file size
# --------------------------------------------------------------------------------------------


def alias_bomb(levels=9, under=None):
    names = "abcdefghijklmnop"
    lines = [f'{names[0]}: &{names[0]} ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", '
             f'"lol"]']
    for i in range(1, levels):
        n, p = names[i], names[i - 1]
        lines.append(f"{n}: &{n} [{', '.join(['*' + p] * 9)}]")
    body = "\n".join(lines) + "\n"
    if under is None:
        return body
    return under + "\n" + textwrap.indent(body, "  " * (under.count("\n") + 2))


@pytest.mark.parametrize("under", [None, "drive:\n  bus:\n    options:"])
def test_alias_bomb_refused(write_file, under):
    # 9^6 = 531441 expanded nodes: refused as soon as the count passes the bound
    path = write_file("bomb.yaml", alias_bomb(6, under))
    e = err(path)
    msg = str(e)
    assert str(path) in msg and f"beyond {MAX_NODES} nodes" in msg, msg
    assert e.origin is not None and e.origin.line is not None


def test_alias_bomb_full_size_refused_cli(capsys, write_file):
    path = write_file("bomb.yaml", alias_bomb(9))
    assert os.path.getsize(path) < 500  # 9^9 = 387M nodes once expanded
    code, _, error = cli(capsys, "check", str(path))
    assert code == 2 and "nodes" in error


#: one mapping used twice through a YAML alias
SHARED_ALIAS = """
    plant: &p
      bias_force_N: 1.2
      viscous_Ns_per_m: 2.5
    robot:
      rfob: *p
    """


def test_small_aliases_still_work(write_file):
    path = write_file("alias.yaml", SHARED_ALIAS)
    assert load_config(path).robot.rfob.bias_force_N == 1.2


def test_set_below_an_alias_changes_that_key_only(write_file):
    path = write_file("alias.yaml", SHARED_ALIAS)
    cfg = load_config(path, ["robot.rfob.viscous_Ns_per_m=3.0"])
    assert cfg.robot.rfob.viscous_Ns_per_m == 3.0 and cfg.plant.viscous_Ns_per_m == 2.5


def test_recursive_alias(write_file):
    path = write_file("rec.yaml", "drive:\n  bus:\n    options: &o {a: *o}\n")
    e = err(path)
    assert "recursive alias" in str(e) and f"{path}:3" in str(e), str(e)


@pytest.mark.parametrize("depth", [500, 50_000])
def test_deep_nesting(write_file, depth):
    path = write_file("deep.yaml", "name: " + "[" * depth + "]" * depth + "\n")
    e = err(path)
    assert "nest" in str(e) and f"{path}:1" in str(e), str(e)


def test_huge_integer(write_file):
    path = write_file("int.yaml", "name: x\nseed: " + "9" * 6000 + "\n")
    e = err(path)
    assert f"{path}:2" in str(e) and "cannot read value" in str(e), str(e)


def test_file_too_large(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text("# " + "x" * MAX_FILE_BYTES + "\nname: big\n")
    e = err(path)
    assert "too large" in str(e) and str(path) in str(e)


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="no /dev/zero")
def test_dev_zero(capsys):
    e = err("/dev/zero")
    assert "not a regular file" in str(e)
    code, _, error = cli(capsys, "check", "/dev/zero")
    assert code == 2 and "not a regular file" in error


def test_fifo_not_opened(tmp_path):
    fifo = tmp_path / "pipe.yaml"
    os.mkfifo(fifo)  # opening it would block: it must be refused from its stat alone

    def release():  # a safety net only: should a reader block, a writer lets it go on (and fail)
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:
            pass

    timer = threading.Timer(60.0, release)
    timer.daemon = True
    timer.start()
    try:
        assert "not a regular file" in str(err(fifo))
    finally:
        timer.cancel()


def test_set_value_alias_bomb():
    e = err({}, ["drive.bus.options=" + "{" + alias_bomb(6).replace("\n", ", ").rstrip(", ") + "}"])
    assert "nodes" in str(e) and str(e).startswith("--set")


# --------------------------------------------------------------------------------------------
# D8: unreadable config and trace files
# --------------------------------------------------------------------------------------------


def test_non_utf8_yaml(tmp_path, capsys):
    path = tmp_path / "latin1.yaml"
    path.write_bytes(b"duration_s: 1\nname: caf\xe9\n")
    e = err(path)
    assert f"{path}:2" in str(e) and "not UTF-8" in str(e) and "byte offset 23" in str(e), str(e)
    code, _, error = cli(capsys, "check", str(path))
    assert code == 2 and "not UTF-8" in error


def test_directory_as_config(tmp_path, capsys):
    assert "is a directory" in str(err(tmp_path))
    code, _, error = cli(capsys, "check", str(tmp_path))
    assert code == 2 and "is a directory" in error


def test_empty_config_path(capsys):
    assert "empty" in str(err(""))
    code, _, error = cli(capsys, "check", "")
    assert code == 2 and "empty" in error


def test_included_directory(write_file, tmp_path):
    (tmp_path / "drives").mkdir()
    path = write_file("inc.yaml", "include: drives\n")
    e = err(path)
    assert e.key == "include" and "is a directory" in str(e) and f"{path}:1" in str(e)


def test_non_utf8_trace(write_file, tmp_path):
    (tmp_path / "t.csv").write_bytes(b"t,rtt\n0,0.1\n1,0.1\xff\n")
    path = write_file("t.yaml", "duration_s: 1\nlink:\n  round_trip: {kind: trace, file: t.csv}\n")
    e = err(path)
    assert e.key == "link.round_trip.file" and "not UTF-8" in str(e) and ":3" in str(e), str(e)


def test_trace_is_a_directory(write_file, tmp_path):
    (tmp_path / "d.csv").mkdir()
    path = write_file("t.yaml", "duration_s: 1\nlink:\n  round_trip: {kind: trace, file: d.csv}\n")
    assert "is a directory" in str(err(path))


# --------------------------------------------------------------------------------------------
# D9: sizes have upper bounds, and a memory estimate
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("override, key", [
    ("duration_s=1e308", "duration_s"),
    ("duration_s=1e300", "duration_s"),
    ("duration_s=1e10", "duration_s"),  # 1e13 cycles at 1 ms
    ("sample_time_s=1e-320", "sample_time_s"),
    ("sample_time_s=1e-9", "sample_time_s"),
    ("controller.history_s=1e7", "controller.history_s"),
    ("link.max_delay_s=1e7", "link.max_delay_s"),
    ("estimator.window_s=1e308", "estimator.window_s"),
    ("estimator.window_s=1e6", "estimator.window_s"),
    (f"seed={2**64}", "seed"),
    (f"seed={2**63 - 1}", "seed"),
    ("seed=-1", "seed"),
    ("safety.force_limit_cycles=1e12", "safety.force_limit_cycles"),
    ("drive.bus.bitrate=1e30", "drive.bus.bitrate"),
])
def test_size_bounds(override, key):
    e = set_err(override)
    assert e.key == key, str(e)


def test_largest_seed_accepted():
    from hil.scenarios import resolve

    assert load_config(resolve(T2), [f"seed={config_mod.SEED_MAX}"]).seed == 2**63 - 2


def test_memory_budget_names_dominant_key():
    from hil.scenarios import resolve

    # 3600 s of Smith history at 1 us: 57 GB

    with pytest.raises(ConfigError) as exc:
        load_config(resolve(T7), ["sample_time_s=1e-6", "controller.history_s=3600",
                                  "robot.velocity_cutoff_rad_s=1000", "duration_s=1"])
    e = exc.value
    assert e.key == "controller.history_s" and "GiB" in str(e), str(e)
    with pytest.raises(ConfigError) as exc:
        load_config(resolve(T7), ["sample_time_s=1e-5", "estimator.window_s=3000",
                                  "controller.history_s=3600", "estimator.max_lag_s=0.5",
                                  "duration_s=1"])
    assert exc.value.key == "estimator.window_s", str(exc.value)


def test_memory_estimate_of_scenarios_is_small():
    from hil.scenarios import resolve

    cfg = load_config(resolve(T7))
    parts = memory_estimate(cfg)
    assert set(parts) >= {"controller.history_s", "link.max_delay_s", "estimator.window_s"}
    assert sum(parts.values()) < 50e6
    assert 0 < memory_budget() <= 4 * 2**30
    # linear in the span: twice the history, twice its bytes (within the constant)
    cfg2 = load_config(resolve(T7), ["controller.history_s=2"])
    assert memory_estimate(cfg2)["controller.history_s"] == pytest.approx(
        2 * parts["controller.history_s"], rel=1e-3)


# --------------------------------------------------------------------------------------------
# D15: hil scenarios lists an unreadable file instead of crashing
# --------------------------------------------------------------------------------------------


def test_scenarios_lists_unreadable(tmp_path, monkeypatch, capsys):
    d = tmp_path / "scenarios"
    d.mkdir()
    (d / "good.yaml").write_text("description: a good one\n")
    (d / "latin1.yaml").write_bytes(b"description: caf\xe9\n")
    (d / "list.yaml").write_text("- 1\n- 2\n")
    (d / "broken.yaml").write_text("description: [\n")
    (d / "dir.yaml").mkdir()
    monkeypatch.setenv("SMITH_HIL_CONFIGS", str(tmp_path))
    got = dict(list_scenarios())
    assert got["good"] == "a good one"
    assert got["latin1"].startswith("(unreadable: ") and "UTF-8" in got["latin1"]
    assert got["list"].startswith("(unreadable: ") and "not a mapping" in got["list"]
    assert got["broken"].startswith("(unreadable: ")
    assert got["dir"].startswith("(unreadable: ") and "directory" in got["dir"]
    code, out, _ = cli(capsys, "scenarios")
    assert code == 0 and "latin1" in out and "(unreadable" in out


# --------------------------------------------------------------------------------------------
# D16: trace CSVs
# --------------------------------------------------------------------------------------------


def _trace_cfg(write_file, body, extra=""):
    write_file("tr.csv", body)
    return write_file("tr.yaml", f"duration_s: 1.0\nlink:\n  round_trip: {{kind: trace, "
                                 f"file: tr.csv{extra}}}\n")


@pytest.mark.parametrize("body, line, words", [
    ("# head\n\nt,rtt\n0,0.1\n# mid\n\n1,abc\n", 7, "not a number"),
    ("t,rtt\n# c\n0,0.1\n1_0,0.1\n", 4, "not a number: '1_0'"),
    ("t,rtt\n0,0.1\n0x1,0.1\n", 3, "not a number"),
    ("# c\nt,rtt\n0,0.1\n\n1,0.2,3\n", 5, "columns"),
    ("t,rtt\n0,0.1\n# c\n1,inf\n", 4, "non-finite"),
    ("t,rtt\n0,0.1\n#\n2,0.1\n\n1,0.1\n", 6, "increasing"),
    ("# only\nt,forward,backward\n0,0.1,nan\n", 3, "non-finite"),
    ("# a\n\ntime,rtt\n0,0.1\n", 3, "header"),
])
def test_trace_errors_name_the_real_line(write_file, body, line, words):
    path = _trace_cfg(write_file, body)
    e = err(path)
    msg = str(e)
    assert e.key == "link.round_trip.file" and words in msg and f"line {line}:" in msg, msg


def test_trace_read_once_and_cached(write_file):
    n = 100_000
    t = np.arange(n) * 1e-3
    rows = "\n".join(f"{a:.3f},{0.1 + 0.01 * np.sin(a):.5f},{0.1:.5f}" for a in t)
    path = write_file("big.csv", "# generated\nt,forward,backward\n" + rows + "\n")
    a = read_trace(str(path))
    b = read_trace(str(path))
    assert a["t"] is b["t"] and a["t"].shape == (n,) and a["t"][-1] == pytest.approx(99.999)
    assert not a["forward"].flags.writeable
    assert a["forward"][1] == pytest.approx(0.1 + 0.01 * np.sin(1e-3), abs=1e-5)
    # a new file at the same path (another size) is read again
    path.write_text("t,rtt\n0,0.2\n1,0.3\n")
    c = read_trace(str(path))
    assert list(c["rtt"]) == [0.2, 0.3]


def test_trace_shorter_than_run(write_file):
    path = _trace_cfg(write_file, "t,rtt\n0,0.1\n0.5,0.1\n")
    e = err(path)
    assert e.key == "link.round_trip.file" and "extend: hold" in str(e), str(e)
    path = _trace_cfg(write_file, "t,rtt\n0,0.1\n0.5,0.1\n", ", extend: hold")
    assert load_config(path).link.round_trip.extend == "hold"
    # starting after t = 0 is the same problem
    path = _trace_cfg(write_file, "t,rtt\n0.5,0.1\n2,0.1\n")
    assert "extend: hold" in str(err(path))
    # and a --set of the duration is blamed for it
    path = _trace_cfg(write_file, "t,rtt\n0,0.1\n1,0.1\n")
    load_config(path)
    e = err(path, ["duration_s=5"])
    assert e.key == "duration_s" and str(e).startswith("--set")


def test_builtin_trace_scenario_covers_its_run():
    from hil.scenarios import resolve

    assert load_config(resolve("trace-replay")).link.round_trip.extend == "error"


# --------------------------------------------------------------------------------------------
# D17: merge keys, bus options, interfaces, error origins, messages
# --------------------------------------------------------------------------------------------


def test_merge_key_with_override(write_file):
    path = write_file("m.yaml", """
        plant: &bias
          bias_force_N: 1.5
          viscous_Ns_per_m: 2.0
        robot:
          rfob:
            <<: *bias
            viscous_Ns_per_m: 2.5
        """)
    rfob = load_config(path).robot.rfob
    assert rfob.bias_force_N == 1.5 and rfob.viscous_Ns_per_m == 2.5


def test_merge_precedence_and_explicit_duplicates(write_file):
    path = write_file("m2.yaml", """
        plant: &a {bias_force_N: 1.0, viscous_Ns_per_m: 1.0}
        robot:
          rfob:
            <<: [*a, {bias_force_N: 2.0, bias_ripple_N: 0.2}]
        """)
    rfob = load_config(path).robot.rfob
    assert rfob.bias_force_N == 1.0 and rfob.bias_ripple_N == 0.2  # the first merged wins
    path = write_file("m3.yaml", """
        plant: &a {bias_force_N: 1.0}
        robot:
          rfob:
            <<: *a
            viscous_Ns_per_m: 2.5
            viscous_Ns_per_m: 2.6
        """)
    e = err(path)
    assert "duplicate key 'viscous_Ns_per_m'" in str(e) and f"{path}:6" in str(e)
    # a merged value that is wrong is reported where it was written
    path = write_file("m4.yaml", """
        plant: &a {bias_force_N: 1.0, mass_kg: 2.0}
        robot:
          rfob:
            <<: *a
        """)
    e = err(path)
    assert e.key == "robot.rfob.mass_kg" and f"{path}:1" in str(e), str(e)


def test_merge_of_a_scalar_refused(write_file):
    path = write_file("m.yaml", "plant:\n  <<: 3\n")
    assert "merge key" in str(err(path))


def hub(**options):
    return {"drive": {"kind": "canopen", "bus": {"interface": "socketcand", "channel": "can0",
                                                  "options": options}}}


def test_bus_options_checked_against_the_interface():
    load_config(hub(host="127.0.0.1", port=29536, tcp_tune=False))
    e = err(hub(host="127.0.0.1", prot=29536))
    assert e.key == "drive.bus.options.prot" and "did you mean 'port'" in str(e), str(e)
    e = err(hub(bitrate=500000))
    assert e.key == "drive.bus.options.bitrate"


def test_bus_option_typo_file_line(write_file):
    path = write_file("b.yaml", """
        drive:
          kind: canopen
          bus:
            interface: virtual
            options:
              receive_own_messages: false
              recieve_own_messages: true
        """)
    e = err(path)
    assert e.key == "drive.bus.options.recieve_own_messages" and f"{path}:7" in str(e), str(e)
    assert "did you mean 'receive_own_messages'" in str(e)


def test_unknown_bus_interface(capsys):
    e = err({"drive": {"kind": "canopen", "bus": {"interface": "nosuch"}}})
    assert e.key == "drive.bus.interface" and "socketcan" in str(e) and "hilsync" in str(e)
    code, _, error = cli(capsys, "check", T7, "--drive", _drive("virtual-servo-inprocess.yaml"),
                         "--set", "drive.bus.interface=nosuch")
    assert code == 2 and "--set: drive.bus.interface: unknown python-can interface" in error


def test_missing_eds(tmp_path):
    e = err({"drive": {"kind": "canopen", "eds": str(tmp_path / "none.eds")}})
    assert e.key == "drive.eds" and "not found" in str(e)
    e = err({"drive": {"kind": "canopen", "eds": str(tmp_path)}})
    assert e.key == "drive.eds" and "regular file" in str(e)


def test_jitter_error_names_jitter():
    e = set_err("link.jitter_s=1")
    assert e.key == "link.jitter_s" and str(e).startswith("--set: link.jitter_s:"), str(e)


def test_cross_field_blames_the_set_key():
    e = set_err("controller.history_s=0.1")
    assert e.key == "controller.history_s", str(e)


def test_no_type_names_of_internal_classes(write_file):
    path = write_file("m.yaml", "plant:\n  mass_kg: {a: 1}\nrobot:\n  dob: [1]\n")
    msg = str(err(path))
    assert "SourceMap" not in msg and "a mapping" in msg, msg
    msg = str(err({"robot": {"dob": [1]}}))
    assert "a list" in msg and "(list)" not in msg
