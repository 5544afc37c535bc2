"""Shared helpers for the benchmark scripts (run from the repository root)."""
from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


def scenario_path(name: str) -> str:
    return os.path.join(ROOT, "configs", "scenarios", f"{name}.yaml")


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def table(rows: list[list], header: list[str]) -> str:
    cols = [header] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cols) for i in range(len(header))]

    def line(r: list[str]) -> str:
        return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))

    return "\n".join([line(header), line(["-" * w for w in widths])] + [line(r) for r in cols[1:]])


def load_line(when: str) -> str:
    """``load average WHEN: 1 5 15 (N cores)``: what else the machine ran beside a benchmark."""
    a, b, c = os.getloadavg()
    return f"load average {when}: {a:.2f} {b:.2f} {c:.2f} ({os.cpu_count()} cores)"
