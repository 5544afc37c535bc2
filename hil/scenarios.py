"""Built-in scenarios: the YAML files in ``configs/scenarios/``."""
from __future__ import annotations

import os
from pathlib import Path

import yaml


def configs_dir() -> Path:
    """The configs folder: ``$SMITH_HIL_CONFIGS`` or the one beside the installed packages."""
    env = os.environ.get("SMITH_HIL_CONFIGS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "configs"


def scenario_dir() -> Path:
    return configs_dir() / "scenarios"


def list_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every built-in scenario, sorted by name."""
    out = []
    for path in sorted(scenario_dir().glob("*.yaml")):
        try:
            with open(path, encoding="utf-8") as fh:
                data = yaml.safe_load(fh) or {}
            desc = str(data.get("description", "")).strip().splitlines()
        except (OSError, yaml.YAMLError):
            desc = ["(unreadable)"]
        out.append((path.stem, desc[0] if desc else ""))
    return out


def resolve(name_or_path: str) -> Path:
    """A file path as given, else the built-in scenario of that name."""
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
