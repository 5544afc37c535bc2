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
