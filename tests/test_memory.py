"""Memory does not grow with the length of a session (lockstep, recording written)."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
CHILD = """
import json, resource, sys, tempfile
sys.path.insert(0, {repo!r})
from hil.config import load_config
from hil.recorder import read_recording
from hil.session import Session
cfg = load_config({path!r}, ["duration_s={duration}", "recording.plots=false",
                             "recording.format={fmt}"])
with tempfile.TemporaryDirectory() as d:
    res = Session(cfg, out_dir=d).run()
    n = res.summary["cycles"]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # the recording is complete (read back decimated, after the peak of the run was taken)
    rows = read_recording(d, columns=("t",), max_rows=1000).rows
print(json.dumps({{"outcome": res.outcome, "cycles": n, "rows": rows, "peak_kib": peak}}))
from hil.cli.main import exit_without_static_destructors  # as hil ends (hil.cli.main.console)
exit_without_static_destructors(0)
"""


def peak_kib(duration_s, fmt):
    path = REPO / "configs" / "scenarios" / "thesis7-self-correcting-sine.yaml"
    code = CHILD.format(repo=str(REPO), path=str(path), duration=duration_s, fmt=fmt)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=False, cwd=REPO)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["outcome"] == "completed"
    assert info["cycles"] == info["rows"] == int(duration_s * 1000)
    return info["peak_kib"]


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_peak_memory_flat_in_session_length(fmt):
    short, long = peak_kib(300, fmt), peak_kib(1200, fmt)
    # before: 113 MiB vs 331 MiB (everything sized by the number of cycles)
    assert long < 1.2 * short, (short, long)
