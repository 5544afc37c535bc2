"""Built-in scenarios: the YAML files in ``configs/scenarios/`` (see :func:`configs_dir`)."""
from __future__ import annotations

import os
from pathlib import Path

from hil.yamlsource import SourceError, load_yaml_file


def configs_dir() -> Path:
    """The configs folder: ``$SMITH_HIL_CONFIGS``; else the one installed with the package
    (``hil/configs/`` in a wheel); else the checkout's top-level ``configs/`` (an editable
    install, or the source tree on ``sys.path``)."""
    env = os.environ.get("SMITH_HIL_CONFIGS")
    if env:
        return Path(env)
    from importlib.resources import files

    packaged = Path(str(files("hil") / "configs"))
    if packaged.is_dir():
        return packaged
    return Path(__file__).resolve().parent.parent / "configs"


def scenario_dir() -> Path:
    return configs_dir() / "scenarios"


def list_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every built-in scenario, sorted by name.

    A file that cannot be read as a YAML mapping is listed with ``(unreadable: why)``.
    """
    out = []
    for path in sorted(scenario_dir().glob("*.yaml")):
        out.append((path.stem, _description(path)))
    return out


def _description(path: Path) -> str:
    try:
        data = load_yaml_file(path)
    except SourceError as exc:
        line = exc.origin.line if exc.origin is not None else None
        return f"(unreadable: {f'line {line}: ' if line else ''}{exc.message})"
    if data is None:
        return ""
    if not isinstance(data, dict):
        return f"(unreadable: top level is a {type(data).__name__}, not a mapping)"
    lines = str(data.get("description", "")).strip().splitlines()
    return lines[0] if lines else ""


def resolve(name_or_path: str) -> Path:
    """A file path as given, else the built-in scenario of that name."""
    if not name_or_path.strip():
        raise FileNotFoundError("no scenario or file given (an empty name; see `hil scenarios`)")
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    candidate = scenario_dir() / f"{name_or_path}.yaml"
    if candidate.exists():
        return candidate
    import difflib

    names = [n for n, _ in list_scenarios()]
    near = difflib.get_close_matches(name_or_path, names, n=1)
    hint = f"; did you mean {near[0]!r}?" if near else ""
    raise FileNotFoundError(f"no scenario or file named {name_or_path!r}{hint} "
                            f"(see `hil scenarios`)")
