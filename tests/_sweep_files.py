"""Files of the sweep tests: a spec written from an indented YAML text, the journal's rows."""
from __future__ import annotations

import csv
import textwrap


def write(tmp_path, text, name="spec.yaml"):
    """``text`` (dedented) into ``tmp_path / name``; returns the path."""
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def rows(out):
    """The rows of ``out/results.csv`` as dicts."""
    with open(out / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))
