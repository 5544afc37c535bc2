"""Shared fixtures for the simulated-loop tests (no bus, no device, everything in tmp_path)."""
from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "configs" / "scenarios"
THESIS = {
    1: "thesis1-no-compensation",
    2: "thesis2-smith-right-delay",
    3: "thesis3-smith-wrong-delay",
    4: "thesis4-cdob",
}


@pytest.fixture
def write_file(tmp_path):
    """``write_file(name, text)`` -> Path: writes dedented ``text`` under tmp_path."""

    def write(name: str, text: str) -> Path:
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text).lstrip("\n"), encoding="utf-8")
        return path

    return write


@pytest.fixture
def scenario():
    """``scenario(n)`` -> Path of the built-in thesis scenario n (1..4)."""

    def path(n: int) -> Path:
        return SCENARIOS / f"{THESIS[n]}.yaml"

    return path
