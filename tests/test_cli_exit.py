"""How a ``hil`` process ends once pyarrow is loaded (:func:`hil.cli.main.console`).

Arrow's thread pools are torn down by a C++ static destructor that can abort a busy process
after its work is done; the console entry ends such a process with ``os._exit`` after doing
what the interpreter's exit does. These tests pin that it still does all of that. How often
the plain exit aborts, and that this one does not, is measured by ``bench/exit_abort.py``.
"""
import subprocess
import sys
import textwrap
from importlib.metadata import entry_points
from pathlib import Path

import pytest

from hil.cli import main as cli_main

SCRIPT = textwrap.dedent("""
    import atexit, sys, threading, time
    from pathlib import Path
    out = Path(sys.argv[1])
    if sys.argv[2] == "arrow":
        import pyarrow
    def later():
        time.sleep(0.2)
        (out / "thread").write_text("joined")
    threading.Thread(target=later).start()  # non-daemon: the exit waits for it
    atexit.register(lambda: (out / "atexit").write_text("ran"))
    kept = open(out / "open.txt", "w")  # never closed: its buffer is flushed at the end
    kept.write("written, not closed")
    class Placeholder:  # as canopen's Network placeholder: every attribute raises
        def __getattribute__(self, name):
            raise RuntimeError("no network assigned")
    placeholder = Placeholder()
    sys.stdout.write("partial line, no newline, still buffered")
    sys.argv = ["hil", "check", str(out / "missing.yaml")]
    from hil.cli.main import console
    console()
    (out / "after").write_text("console() returned")
""")


@pytest.mark.parametrize("arrow", ["arrow", "plain"])
def test_console_ends_the_process_as_the_interpreter_would(tmp_path, arrow):
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), arrow],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr  # hil check's own code: bad input
    assert "missing.yaml: config file not found" in p.stderr
    assert p.stdout == "partial line, no newline, still buffered"  # flushed before the end
    assert (tmp_path / "atexit").read_text() == "ran"
    assert (tmp_path / "thread").read_text() == "joined"
    assert (tmp_path / "open.txt").read_text() == "written, not closed"
    assert not (tmp_path / "after").exists()  # console() does not return


def test_the_hil_command_is_the_console_entry():
    (hil,) = entry_points(group="console_scripts", name="hil")
    assert hil.load() is cli_main.console


def test_the_readme_main_job_exits_0_with_its_plots(tmp_path):
    """``make demo``'s command, shortened: a CANopen drive in process (canopen's objects on
    the heap) and plots drawn from the recording read back (pyarrow loaded), so it ends
    through the exit above."""
    root = Path(__file__).resolve().parent.parent
    hil = Path(sys.executable).with_name("hil")
    p = subprocess.run([str(hil), "run", "thesis7-self-correcting-sine", "--drive",
                        str(root / "configs" / "drives" / "virtual-servo-inprocess.yaml"),
                        "--out", str(tmp_path / "demo"), "--set", "duration_s=2"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert "completed" in p.stdout
    assert len(list((tmp_path / "demo").glob("*.png"))) == 4
