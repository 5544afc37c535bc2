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


def run_on_pool(spec_path, out, workers=2):
    """The sweep of ``spec_path`` into ``out`` on a local process pool of ``workers``; its
    SweepResult (the pool closed whatever happens)."""
    from hil.sweep.engines import ProcessPool
    from hil.sweep.runner import run_sweep
    from hil.sweep.spec import load_spec

    engine = ProcessPool(workers)
    try:
        return run_sweep(load_spec(spec_path), out, engine, progress=False)
    finally:
        engine.close()
