"""``hil join MASTER_DIR ROBOT_DIR``: a split bilateral run's two recordings as one, its
metrics on the slave's own values (docs/link-protocol.md §11)."""
from __future__ import annotations

from hil.cli.common import run_on_recordings

#: the metrics printed, truth against as received: (key, scale, unit)
SHOWN = (("position_error_rms_m", 1e3, "mm"), ("position_tracking_rms_m", 1e3, "mm"),
         ("force_tracking_rel_rms", 1.0, ""), ("max_penetration_m", 1e3, "mm"),
         ("peak_contact_force_N", 1.0, "N"), ("contact_force_error_rel", 1.0, ""))


def register(sub) -> None:
    p = sub.add_parser("join", help="join a split bilateral run's master and robot recordings "
                                    "(metrics on the slave's own values)")
    p.add_argument("master_dir", metavar="MASTER_DIR", help="the master's run directory "
                   "(hil run ... --set link.transport=udp --out MASTER_DIR)")
    p.add_argument("robot_dir", metavar="ROBOT_DIR", help="the robot node's directory "
                   "(hil robot ... --out ROBOT_DIR)")
    p.add_argument("--out", metavar="DIR", help="write there (default: MASTER_DIR/joined)")
    p.add_argument("--force", action="store_true", help="replace what is there")
    p.set_defaults(func=run)


def _fmt(v, scale: float, unit: str) -> str:
    return "-" if v is None else f"{v * scale:.4g}{(' ' + unit) if unit else ''}"


def run(args) -> int:
    import json

    from hil.node.join import JoinError, join
    from hil.recorder import RecordingError

    def call():
        out, joined, warnings = join(args.master_dir, args.robot_dir, args.out, args.force)
        return (out, joined), warnings

    out, joined = run_on_recordings(call, args.master_dir, (JoinError, RecordingError))
    meta = json.loads((out / "run.json").read_text())
    before = meta.get("metrics_as_received", {})
    print(f"joined: {out} ({joined.matched} of {meta['joined']['master_cycles']} cycles "
          f"given the robot's values)")
    print(f"  {'metric':<26} {'on truth':>12} {'as received':>12}")
    for key, scale, unit in SHOWN:
        a, b = joined.metrics.get(key), before.get(key)
        if a is None and b is None:
            continue
        print(f"  {key:<26} {_fmt(a, scale, unit):>12} {_fmt(b, scale, unit):>12}")
    return 0
