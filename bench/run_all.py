"""Run every benchmark script in turn; exit non-zero if any target failed."""
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ["loop_speed.py", "estimator.py", "quality.py", "can_cycles.py", "serial_cycles.py",
           "realtime_clock.py", "sweep.py", "start_guess.py"]

failed = []
for name in SCRIPTS:
    path = HERE / name
    if not path.exists():
        continue
    print(f"\n=== {name} ===", flush=True)
    if subprocess.call([sys.executable, str(path)], cwd=HERE.parent) != 0:
        failed.append(name)
print("\nall targets met" if not failed else f"\ntargets missed in: {', '.join(failed)}")
sys.exit(1 if failed else 0)
