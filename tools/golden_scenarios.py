"""Record every built-in scenario on the direct backend, or compare two such recordings.

    python tools/golden_scenarios.py record OUT [--duration 6]
    python tools/golden_scenarios.py record-bilateral OUT
    python tools/golden_scenarios.py compare BEFORE AFTER

``record`` runs each ``configs/scenarios/*.yaml`` for ``--duration`` seconds (lockstep, no
plots) into ``OUT/NAME``, plus two with jitter and loss (``link.jitter_s=0.001``,
``link.loss_probability=0.02``, ``seed=3``) into ``OUT/NAME-jl``. ``compare`` checks that
``samples.csv`` and ``diagnostics.csv`` of every recording in BEFORE are byte for byte those
in AFTER; exit 0 when all are, 1 otherwise. Record before a change that must keep behaviour,
record again after, compare.

``record-bilateral`` runs every bilateral scenario whose drives are on the direct backend,
whole, into ``OUT/NAME``, and each again under the variants of :data:`BILATERAL_VARIANTS`
(jitter and loss; the delay source echo and fused; the Smith predictors on the mass model)
into ``OUT/NAME-VARIANT`` (``compare`` then checks ``samples.csv``; a bilateral run writes no
diagnostics.csv).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "configs" / "scenarios"
FILES = ("samples.csv", "diagnostics.csv")
JITTER_LOSS = ("link.jitter_s=0.001", "link.loss_probability=0.02", "seed=3")
JITTER_LOSS_SCENARIOS = ("thesis7-self-correcting-sine", "thesis9b-contact-sine")
#: bilateral variants (name, overrides), each run on every direct bilateral scenario
BILATERAL_VARIANTS = (
    ("jl", JITTER_LOSS),
    ("echo", ("bilateral.delay_source=echo",)),
    ("fused", ("bilateral.delay_source=fused", "link.loss_probability=0.3", "seed=5")),
    ("mass", ("bilateral.slave_model=mass",)),
)


def record(out: Path, duration_s: float) -> int:
    from hil.bilateral import scenario_is_bilateral
    from hil.config import load_config
    from hil.session import Session

    runs = [(p.stem, p, ()) for p in sorted(SCENARIOS.glob("*.yaml"))
            if not scenario_is_bilateral(p)]  # single-axis scenarios only
    runs += [(f"{n}-jl", SCENARIOS / f"{n}.yaml", JITTER_LOSS) for n in JITTER_LOSS_SCENARIOS]
    for name, path, extra in runs:
        cfg = load_config(path, [f"duration_s={duration_s}", "recording.plots=false", *extra])
        res = Session(cfg, out_dir=out / name).run()
        print(f"{name}: {res.outcome} {res.stop_reason}".rstrip())
    return 0


def record_bilateral(out: Path) -> int:
    from hil.bilateral import load_bilateral, scenario_is_bilateral
    from hil.bilateral_session import run_bilateral

    for p in sorted(SCENARIOS.glob("*.yaml")):
        if not scenario_is_bilateral(p):
            continue
        loaded = load_bilateral(p)
        if loaded.master.drive.kind != "direct":
            continue
        for variant, extra in (("", ()), *BILATERAL_VARIANTS):
            name = f"{p.stem}-{variant}" if variant else p.stem
            res = run_bilateral(load_bilateral(p, ["recording.plots=false", *extra]),
                                out / name)
            print(f"{name}: {res.outcome} {res.stop_reason}".rstrip())
    return 0


def compare(before: Path, after: Path) -> int:
    bad = total = 0
    names = sorted(p.parent.name for p in before.glob(f"*/{FILES[0]}"))
    for name in names:
        for f in FILES:
            a, b = before / name / f, after / name / f
            if not a.is_file():
                continue  # a bilateral run writes samples.csv only
            total += 1
            if not b.is_file() or a.read_bytes() != b.read_bytes():
                print(f"DIFF {name}/{f}")
                bad += 1
    print(f"{total - bad} of {total} files identical")
    return 1 if bad or not names else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("--duration", type=float, default=6.0)
    rb = sub.add_parser("record-bilateral")
    rb.add_argument("out", type=Path)
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    args = ap.parse_args(argv)
    if args.cmd == "record":
        return record(args.out, args.duration)
    if args.cmd == "record-bilateral":
        return record_bilateral(args.out)
    return compare(args.before, args.after)


if __name__ == "__main__":
    sys.exit(main())
