"""The channels a session is published and recorded on (MCAP files and the live view alike).

A recording's columns are split over a few topics, each with a JSON schema whose properties
carry the column's unit and meaning, one JSON message per cycle and topic, logged at the
session's clock (``t`` in ns):

- ``/samples``: the loop's signals (reference, position, forces);
- ``/estimator``: the round trip true and estimated, the estimator's gate and confidence;
- ``/status``: the state of each cycle (feedback freshness, lateness, command age);
- ``/events``: the run's events (``start``, ``stop`` with the outcome and stop reason).

A bilateral recording has no per-cycle status columns, so no ``/status``. Every column of a
layout lies on exactly one topic (``t`` on all of them), so a recording read back from its
topics is the recording (:func:`hil.outputs.mcap_file.read_mcap`).
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

#: column -> (unit, meaning) for every column of both recording layouts
UNITS: dict[str, tuple[str, str]] = {
    "t": ("s", "session time (cycle index x sample time)"),
    # single-axis
    "x_ref": ("m", "position reference"),
    "v_ref": ("m/s", "velocity reference"),
    "x": ("m", "position measured at the drive"),
    "v": ("m/s", "velocity (pseudo-derivative of x)"),
    "x_fb": ("m", "position feedback as received by the master (delayed)"),
    "x_pred": ("m", "position the controller used (Smith or CDOB prediction)"),
    "u": ("N", "controller force"),
    "u_f": ("N", "controller force, low-passed (estimator input)"),
    "y_f": ("N", "CDOB reconstruction of the force received (estimator input)"),
    "d_cdob": ("N", "communication disturbance (CDOB)"),
    "f_applied": ("N", "force applied by the drive"),
    "f_dis": ("N", "disturbance force (DOB)"),
    "f_ext": ("N", "external (reaction) force, true"),
    "f_ext_est": ("N", "external (reaction) force, estimated by the RFOB"),
    "rtt_true": ("s", "effective round trip of the feedback in use, true"),
    "rtt_est": ("s", "round trip used by the Smith predictor (estimate)"),
    "est_r": ("1", "Pearson correlation at the estimate's peak"),
    "rtt_corr": ("s", "raw correlation estimate of the round trip"),
    "rtt_echo": ("s", "round trip from the echoed send time"),
    "est_reason": ("code", "estimator gate reason (run.json est_reason_codes)"),
    "confidence": ("1", "estimator confidence, 0..1"),
    "fresh": ("bool", "1 when the cycle had fresh feedback from the drive"),
    "lateness_s": ("s", "cycle lateness against its deadline (real time)"),
    "fwd_age": ("s", "age of the command the drive applied (forward delay)"),
    # bilateral
    "x_h": ("m", "operator intention"),
    "f_h": ("N", "hand force on the master"),
    "x_m": ("m", "master position"),
    "v_m": ("m/s", "master velocity"),
    "x_s": ("m", "slave position"),
    "v_s": ("m/s", "slave velocity"),
    "x_m_rx": ("m", "master position as the slave received it"),
    "x_s_rx": ("m", "slave position as the master received it"),
    "x_s_pred": ("m", "the compensation's slave position prediction"),
    "f_hat_m": ("N", "master reaction force (RFOB)"),
    "f_hat_s": ("N", "slave reaction force (RFOB)"),
    "f_hat_s_rx": ("N", "slave reaction force as the master received it"),
    "f_hat_s_pred": ("N", "the compensation's slave force prediction"),
    "f_env": ("N", "true environment force on the slave"),
    "u_m": ("N", "master controller force"),
    "u_s": ("N", "slave controller force"),
    "delay_used": ("s", "delay the Smith predictor used"),
    "ke_hat": ("N/m", "identified environment stiffness"),
    "penetration": ("m", "max(0, x_s - x_e), true"),
    "f_hat_m_rx": ("N", "master reaction force as the slave received it"),
}

EVENTS_TOPIC = "/events"
EVENTS_SCHEMA = {
    "title": "hil.Event",
    "description": "A run event: start (the run's name and settings), stop (outcome, reason)",
    "type": "object",
    "properties": {
        "t": {"type": "number", "description": "session time [s]"},
        "event": {"type": "string", "description": "start | stop"},
        "name": {"type": "string", "description": "scenario name"},
        "outcome": {"type": "string",
                    "description": "running | completed | safety_stop | interrupted | error"},
        "stop_reason": {"type": "string", "description": "why the run stopped ('' when completed)"},
        "detail": {"type": "object", "description": "more: sample time, reason codes, metrics"},
    },
}


@dataclass(frozen=True)
class Topic:
    """One channel: its topic, schema name and the record-buffer columns it carries."""

    topic: str
    schema_name: str
    title: str
    columns: tuple[str, ...]
    #: the columns' indices in the record buffer
    index: tuple[int, ...]

    def schema(self) -> dict:
        """The JSON schema of one message (every value a number, or null for NaN/inf)."""
        props = {c: {"type": ["number", "null"],
                     "description": f"{UNITS.get(c, ('', c))[1]} [{UNITS.get(c, ('', ''))[0]}]"}
                 for c in self.columns}
        return {"title": self.schema_name, "description": self.title, "type": "object",
                "properties": props, "required": list(self.columns)}

    def schema_bytes(self) -> bytes:
        return json.dumps(self.schema()).encode()



@dataclass(frozen=True)
class Layout:
    """The topics of one recording layout (single-axis or bilateral)."""

    kind: str
    columns: tuple[str, ...]
    topics: tuple[Topic, ...]

    def encode(self, rec: np.ndarray, r0: int, r1: int) -> list[tuple[Topic, list[bytes]]]:
        """Rows ``r0:r1`` of a record buffer as each topic's messages (one per row)."""
        return [(tp, encode_rows(rec, r0, r1, tp)) for tp in self.topics]


def _layout(kind: str, columns: Sequence[str], groups: Sequence[tuple[str, str, str, tuple]]
            ) -> Layout:
    idx = {c: i for i, c in enumerate(columns)}
    placed = {c for g in groups for c in g[3]}
    rest = tuple(c for c in columns if c != "t" and c not in placed)
    topics = []
    for topic, name, title, cols in groups:
        if topic == "/samples":
            cols = cols + rest  # anything not placed elsewhere is a sample
        cols = ("t",) + tuple(c for c in cols if c in idx)
        topics.append(Topic(topic, name, title, cols, tuple(idx[c] for c in cols)))
    return Layout(kind, tuple(columns), tuple(topics))


def single_axis_layout() -> Layout:
    from hil._cycle import ALL_COLUMNS

    return _layout("single_axis", ALL_COLUMNS, (
        ("/samples", "hil.Sample", "the loop's signals, one message per cycle", ()),
        ("/estimator", "hil.Estimator", "round trip true and estimated, the estimator's state",
         ("rtt_true", "rtt_est", "est_r", "rtt_corr", "rtt_echo", "est_reason", "confidence")),
        ("/status", "hil.Status", "the cycle's state: feedback freshness, lateness, command age",
         ("fresh", "lateness_s", "fwd_age")),
    ))


def bilateral_layout() -> Layout:
    from hil.bilateral import COLUMNS

    return _layout("bilateral", COLUMNS, (
        ("/samples", "hil.BilateralSample", "both axes' signals, one message per cycle", ()),
        ("/estimator", "hil.BilateralEstimator", "round trip true and estimated, delay used",
         ("rtt_true", "rtt_est", "delay_used", "ke_hat")),
    ))


def encode_rows(rec: np.ndarray, r0: int, r1: int, topic: Topic) -> list[bytes]:
    """One JSON message of ``topic`` per row ``r0:r1`` of the record buffer ``rec``: the
    values as the CSV writes them (9 significant digits: the MCAP and the CSV hold the same
    numbers), NaN and inf as null (JSON has neither)."""
    from hil._csvfmt import json_messages

    return json_messages(np.ascontiguousarray(rec), r0, r1,
                         np.asarray(topic.index, dtype=np.intp), list(topic.columns))


def event(t: float, name: str, what: str, outcome: str, stop_reason: str = "",
          detail: dict | None = None) -> bytes:
    """One ``/events`` message."""
    from hil.recorder import sanitize

    return json.dumps(sanitize({"t": t, "event": what, "name": name, "outcome": outcome,
                                "stop_reason": stop_reason, "detail": detail or {}}),
                      default=str, allow_nan=False).encode()


def log_time_ns(t: float) -> int:
    """A session time [s] as an MCAP/Foxglove log time [ns] (never negative)."""
    if not np.isfinite(t) or t < 0:
        return 0
    return int(round(t * 1e9))
