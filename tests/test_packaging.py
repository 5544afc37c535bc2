"""The package as a user gets it: a wheel built from the checkout, installed (not editable) in a
fresh virtual environment, finds its built-in scenarios and runs one (issue 21 E13)."""
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    dist = tmp_path_factory.mktemp("dist")
    # --no-build-isolation: the build requirements are this environment's (no download)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "--no-index", "-q", "-w", str(dist), str(ROOT)],
                       capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stdout + r.stderr
    (whl,) = dist.glob("smith_hil-*.whl")
    return whl


@pytest.mark.slow
def test_wheel_carries_the_configs(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in sorted((ROOT / "configs").rglob("*")):
        if f.is_file():
            assert "hil/" + f.relative_to(ROOT).as_posix() in names, f"{f} not in the wheel"


@pytest.mark.slow
def test_installed_wheel_lists_and_runs_builtin_scenarios(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=300)
    py = venv / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # the dependencies (numpy, python-can, ...) from this environment's site-packages, added at
    # the end of sys.path without running its .pth files (so this checkout's editable install
    # stays out); the package itself from the wheel, installed by this pip into the new venv
    deps = sysconfig.get_paths()["purelib"]
    Path(purelib, "zz_deps.pth").write_text(f"import sys; sys.path.append({deps!r})\n")
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q",
                        "--no-deps", "--no-index", str(wheel)], capture_output=True, text=True,
                       timeout=600)
    if r.returncode != 0 and "no such option: --python" in r.stderr:
        pytest.skip("pip too old for --python")
    assert r.returncode == 0, r.stdout + r.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("SMITH_HIL_CONFIGS", "PYTHONPATH")}
    work = tmp_path / "elsewhere"  # not the checkout: nothing found by the working directory
    work.mkdir()
    where = subprocess.run([str(py), "-c", "import hil, hil.scenarios as s; print(hil.__file__); "
                            "print(s.configs_dir())"], capture_output=True, text=True, cwd=work,
                           env=env, timeout=120)
    assert where.returncode == 0, where.stderr
    hil_file, configs = where.stdout.split()
    assert hil_file.startswith(str(venv)) and configs.startswith(str(venv)), where.stdout
    hil = str(venv / "bin" / "hil")
    r = subprocess.run([hil, "scenarios"], capture_output=True, text=True, cwd=work, env=env,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    listed = {line.split()[0] for line in r.stdout.splitlines() if line.strip()}
    assert {p.stem for p in (ROOT / "configs/scenarios").glob("*.yaml")} == listed
    # a built-in scenario that includes a drive file and one that replays a trace file, both
    # reached from the installed configs by their relative paths
    for name in ("thesis4-cdob", "trace-replay"):
        r = subprocess.run([hil, "run", name, "--quiet", "--set", "duration_s=0.3",
                            "--out", str(work / name)], capture_output=True, text=True,
                           cwd=work, env=env, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
        assert (work / name / "run.json").is_file()
        assert (work / name / "position.png").is_file()
