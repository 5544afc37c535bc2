"""The recording's columns: name, unit and meaning, in one place.

:data:`SINGLE_AXIS` describes a single-axis run's columns (``samples.csv`` then
``diagnostics.csv``, or one ``samples.parquet``), in the order of the compiled cycle's
record buffer (:data:`hil._cycle.ALL_COLUMNS`); :data:`BILATERAL` a bilateral run's
``samples.csv`` (:data:`hil.bilateral.COLUMNS`). The same descriptions are

* the tables of ``docs/recording.md`` (``python -m hil.columns --write docs/recording.md``
  regenerates them; ``tests/test_columns.py`` fails when the page and the code differ), and
* the Parquet field metadata of ``samples.parquet`` (:func:`parquet_metadata`: keys ``unit``
  and ``description``), so a recording read with any Parquet tool carries its units.

Every quantity is SI. ``truth`` says whether a column is the emulated world's truth (known to a
simulation, not to a controller on real hardware), a measurement, or something the controller
computed (an estimate, a command).
"""
from __future__ import annotations

from dataclasses import dataclass

from hil._cycle import ALL_COLUMNS, COLUMNS, REASONS

#: where a value comes from
TRUTH, MEASURED, COMPUTED, INPUT = "truth", "measured", "computed", "input"


@dataclass(frozen=True)
class Column:
    """One recorded column: ``name``, ``unit`` (SI, ``-`` for a pure number), ``meaning``
    (one sentence, markdown), the file it is in (CSV format) and where its value comes from
    (:data:`TRUTH`, :data:`MEASURED`, :data:`COMPUTED`, :data:`INPUT`)."""

    name: str
    unit: str
    meaning: str
    file: str
    source: str


_S, _D = "samples.csv", "diagnostics.csv"

#: a single-axis run, in record-buffer order (samples.csv's columns first)
SINGLE_AXIS: tuple[Column, ...] = (
    Column("t", "s", "time of the cycle (cycle index times `sample_time_s`)", _S, INPUT),
    Column("x_ref", "m", "position reference (`trajectory`)", _S, INPUT),
    Column("v_ref", "m/s", "velocity reference", _S, INPUT),
    Column("x", "m", "position sampled at the robot (encoder; held over a cycle without fresh "
           "feedback)", _S, MEASURED),
    Column("v", "m/s", "the robot side's velocity: the low-passed difference quotient of `x`",
           _S, COMPUTED),
    Column("x_fb", "m", "the position as the master received it (delayed by the backward link; "
           "the initial position until the first feedback arrives)", _S, MEASURED),
    Column("x_pred", "m", "the position the PD controller acts on: the Smith predictor's or "
           "CDOB's prediction `x̃` (`x_fb` without compensation)", _S, COMPUTED),
    Column("u", "N", "the controller's force command `Mn a_ref` (with the estimator's dither "
           "`estimator.excitation_N`), sent into the forward link", _S, COMPUTED),
    Column("u_f", "N", "estimator input: `u` through the CDOB's low-pass (and the velocity "
           "filter)", _S, COMPUTED),
    Column("y_f", "N", "estimator input: the CDOB's reconstruction of the force the robot "
           "received, `u_f - d` (about `u_f` one round trip ago)", _S, COMPUTED),
    Column("d_cdob", "N", "the CDOB's communication disturbance `d`, about `u(t) - u(t - T)` "
           "low-passed", _S, COMPUTED),
    Column("rtt_true", "s", "the effective round trip of the feedback in use, "
           "`T2(k) + T1(k - T2(k))`, from the sequence number the robot echoes (exact on the "
           "emulated link); empty until the first feedback arrives", _S, TRUTH),
    Column("rtt_est", "s", "the round trip the Smith predictor uses (`smith_adaptive`: the "
           "shaped estimate, from the start value `controller.smith_delay_s` until the first "
           "accepted estimate; `smith`: the fixed delay); with an estimator beside another "
           "kind the shaped estimate; empty otherwise", _S, COMPUTED),
    Column("est_r", "-", "the estimator's correlation peak `r_max` (Pearson, -1..1); empty "
           "without an estimator", _S, COMPUTED),
    Column("f_applied", "N", "the force applied to the motor over the next period: "
           "the command received `u_d` plus `f_dis`, clamped to `safety.force_limit_N` (0 after a stop)", _S, COMPUTED),
    Column("f_dis", "N", "the robot side's disturbance observer (DOB) estimate", _S, COMPUTED),
    Column("f_ext", "N", "the true external (contact) force on the axis, + along +x, from the "
           "emulated plant; empty on a real drive", _S, TRUTH),
    Column("f_ext_est", "N", "the reaction force observer's (RFOB) estimate of `f_ext`: "
           "`f_dis` without the identified bias and friction, sign as `f_ext`", _S, COMPUTED),
    Column("rtt_corr", "s", "the raw correlation estimate of the round trip after the "
           "acceptance delay and the jump gate; empty when gated (see `est_reason`)", _D,
           COMPUTED),
    Column("rtt_echo", "s", "the round trip measured from the echoed sequence number (the "
           "`echo` delay source)", _D, MEASURED),
    Column("est_reason", "-", "the estimator's gate reason, a code that `run.json` "
           "`est_reason_codes` names: " + ", ".join(f"{i} {r}" for i, r in enumerate(REASONS)),
           _D, COMPUTED),
    Column("fresh", "-", "1 when the drive's feedback of this cycle was fresh, 0 when it was "
           "missing and the last values were held", _D, MEASURED),
    Column("lateness_s", "s", "how late the cycle started after its deadline (real time; 0 in "
           "lockstep)", _D, MEASURED),
    Column("fwd_age", "s", "the age of the command the robot applies, cycles since the master "
           "sent it times `sample_time_s` (the forward delay as the robot sees it); empty "
           "until the first command arrives", _D, MEASURED),
    Column("confidence", "-", "the delay shaper's confidence, 0..1: the share of recent cycles "
           "with an accepted estimate (exponential average); empty without an estimator", _D,
           COMPUTED),
)

_B = "samples.csv"

#: a bilateral run's samples.csv (signs and notation: docs/bilateral.md)
BILATERAL: tuple[Column, ...] = (
    Column("t", "s", "time of the cycle", _B, INPUT),
    Column("x_h", "m", "the operator's intention (scripted)", _B, INPUT),
    Column("f_h", "N", "the hand force on the master, + along +x", _B, TRUTH),
    Column("x_m", "m", "master position", _B, MEASURED),
    Column("v_m", "m/s", "master velocity", _B, COMPUTED),
    Column("x_s", "m", "slave position", _B, MEASURED),
    Column("v_s", "m/s", "slave velocity", _B, COMPUTED),
    Column("x_m_rx", "m", "the master's position as the slave received it", _B, MEASURED),
    Column("x_s_rx", "m", "the slave's position as the master received it", _B, MEASURED),
    Column("x_s_pred", "m", "the compensation's prediction `x̃_s` of the slave position", _B,
           COMPUTED),
    Column("f_hat_m", "N", "the master's RFOB reaction force `f̂_m` (the force the axis exerts, "
           "+ along +x)", _B, COMPUTED),
    Column("f_hat_s", "N", "the slave's RFOB reaction force `f̂_s`", _B, COMPUTED),
    Column("f_hat_s_rx", "N", "`f̂_s` as the master received it", _B, MEASURED),
    Column("f_hat_s_pred", "N", "the compensation's prediction `f̃_s`", _B, COMPUTED),
    Column("f_env", "N", "the true environment force on the slave (the plant's contact "
           "force)", _B, TRUTH),
    Column("u_m", "N", "master controller force", _B, COMPUTED),
    Column("u_s", "N", "slave controller force", _B, COMPUTED),
    Column("rtt_true", "s", "the effective round trip of the feedback received (exact on the "
           "emulated link)", _B, TRUTH),
    Column("rtt_est", "s", "the raw delay estimate; empty when gated", _B, COMPUTED),
    Column("delay_used", "s", "the delay the Smith predictor used", _B, COMPUTED),
    Column("ke_hat", "N/m", "the identified environment stiffness", _B, COMPUTED),
    Column("penetration", "m", "`max(0, x_s - x_e)`, true", _B, TRUTH),
    Column("f_hat_m_rx", "N", "the master's `f̂_m` as the slave received it", _B, MEASURED),
)

if tuple(c.name for c in SINGLE_AXIS) != ALL_COLUMNS or any(
        (c.file == _S) != (c.name in COLUMNS) for c in SINGLE_AXIS):
    raise ImportError("hil.columns.SINGLE_AXIS does not describe hil._cycle.ALL_COLUMNS in order")

TABLES = {"single-axis": SINGLE_AXIS, "bilateral": BILATERAL}
_BY_NAME = {name: {c.name: c for c in cols} for name, cols in TABLES.items()}


def column(name: str, kind: str = "single-axis") -> Column:
    """The description of column ``name`` of a ``kind`` recording (``KeyError`` if none)."""
    return _BY_NAME[kind][name]


def parquet_metadata(name: str, kind: str = "single-axis") -> dict[bytes, bytes]:
    """Parquet field metadata of column ``name``: ``unit`` and ``description`` (UTF-8)."""
    c = column(name, kind)
    return {b"unit": c.unit.encode(), b"description": c.meaning.encode()}


def markdown(columns: tuple[Column, ...]) -> str:
    """A markdown table of ``columns``: name, unit, file, source, meaning."""
    lines = ["| column | unit | file (csv) | source | meaning |", "|---|---|---|---|---|"]
    for c in columns:
        meaning = c.meaning.replace("|", "\\|")
        lines.append(f"| `{c.name}` | {c.unit} | {c.file} | {c.source} | {meaning} |")
    return "\n".join(lines) + "\n"


def block(kind: str) -> str:
    """The generated block of ``kind``'s table in docs/recording.md, markers included."""
    return (f"<!-- columns:{kind} (generated by `python -m hil.columns --write "
            f"docs/recording.md`; do not edit) -->\n{markdown(TABLES[kind])}"
            f"<!-- /columns:{kind} -->\n")


def update_page(text: str) -> str:
    """``text`` (docs/recording.md) with each table block replaced by :func:`block`;
    ``ValueError`` when a block's markers are missing."""
    import re

    for kind in TABLES:
        pattern = re.compile(rf"<!-- columns:{kind} .*?<!-- /columns:{kind} -->\n", re.S)
        if not pattern.search(text):
            raise ValueError(f"no <!-- columns:{kind} ... --> block")
        new = block(kind)
        text = pattern.sub(lambda _m: new, text, count=1)  # noqa: B023 (used at once)
    return text


def main(argv: list[str] | None = None) -> int:
    """``python -m hil.columns``: print the tables; ``--write PAGE`` rewrites their blocks in
    PAGE, ``--check PAGE`` exits 1 when PAGE's blocks differ from the code."""
    import argparse
    import sys
    from pathlib import Path

    ap = argparse.ArgumentParser(prog="python -m hil.columns", description=main.__doc__)
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--write", metavar="PAGE")
    group.add_argument("--check", metavar="PAGE")
    args = ap.parse_args(argv)
    if not (args.write or args.check):
        print("\n".join(block(kind) for kind in TABLES), end="")
        return 0
    page = Path(args.write or args.check)
    try:
        text = page.read_text(encoding="utf-8")
        new = update_page(text)
    except (OSError, ValueError) as exc:
        print(f"{page}: {exc}", file=sys.stderr)
        return 2
    if args.check:
        if new != text:
            print(f"{page}: the column tables differ from hil/columns.py (run python -m "
                  f"hil.columns --write {page})", file=sys.stderr)
            return 1
        return 0
    page.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
