"""``hil`` writing into a pipe that closes early (``hil run ... | head``): issue 21 E15."""
import subprocess
import sys
from pathlib import Path

import pytest

HIL = str(Path(sys.executable).with_name("hil"))


@pytest.mark.slow
def test_run_into_a_closed_pipe_finishes_cleanly(tmp_path):
    """The reader of stdout is gone before the summary is printed: no traceback, the
    session's own exit code (0 completed), the plots still written."""
    out = tmp_path / "rec"
    p = subprocess.Popen([HIL, "run", "thesis2-smith-right-delay", "--quiet", "--set",
                          "duration_s=0.3", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()  # as `| head -0`: the first line printed meets a closed pipe
    err = p.stderr.read()
    code = p.wait(timeout=300)
    assert "Traceback" not in err and "internal error" not in err, err
    assert code == 0, err
    assert (out / "run.json").is_file() and (out / "samples.csv").is_file()
    assert sorted(f.name for f in out.glob("*.png")) == sorted(
        ["position.png", "cdob_signals.png", "round_trip.png", "reaction_force.png"])
