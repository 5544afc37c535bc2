"""``samples.mcap``: a recording as an MCAP file, written as the run goes; read back with ``mcap``.

The channels of :mod:`hil.outputs.channels` (JSON messages with JSON schemas, one message
per cycle and topic, log time the session's time in ns), zstd-compressed chunks of
:data:`CHUNK_BYTES`, and at the end a ``/events`` stop message and the run's ``run.json`` as
MCAP metadata (``run``). The values are the CSV's (9 significant digits); parquet is the
exact format.

Written through the Foxglove SDK's MCAP writer (compiled; the live view's SDK, so a file and a
live session carry the same channels): a cycle's three messages cost a few microseconds, where
the pure-Python writer of the ``mcap`` package took about 60. Read back with the ``mcap``
package (:func:`read_mcap`). Memory is flat in the session's length: a chunk is written out as
it fills; the writer keeps one index entry per chunk.

A process killed outright loses the chunk being filled and leaves the file without its
summary; :func:`read_mcap` then reads the complete chunks linearly and calls the recording
truncated.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hil.outputs.channels import EVENTS_SCHEMA, EVENTS_TOPIC, Layout, event, log_time_ns

MCAP = "samples.mcap"
#: uncompressed bytes of messages per chunk (the unit lost when a process is killed)
CHUNK_BYTES = 1 << 21
#: rows decoded together when reading back
READ_BLOCK = 1 << 15


class McapSink:
    """Rows of a record buffer to ``path`` as MCAP messages (see the module's docstring);
    ``detail`` goes into the ``/events`` start message."""

    def __init__(self, path: Path, layout: Layout, name: str = "",
                 detail: dict | None = None) -> None:
        import foxglove
        from foxglove.mcap import MCAPWriteOptions

        self.layout = layout
        self.name = name
        self.ctx = foxglove.Context()
        self.writer = foxglove.open_mcap(
            path, allow_overwrite=True, context=self.ctx,
            writer_options=MCAPWriteOptions(chunk_size=CHUNK_BYTES, profile=""))
        meta = {"layout": layout.kind}
        self._channels = [foxglove.Channel(tp.topic, schema=tp.schema(), context=self.ctx,
                                           metadata=meta) for tp in layout.topics]
        self._events = foxglove.Channel(EVENTS_TOPIC, schema=EVENTS_SCHEMA, context=self.ctx,
                                        metadata=meta)
        self._open = True
        self.last_t = 0.0
        self.add_event(0.0, "start", "running", "", detail)

    def add_event(self, t: float, what: str, outcome: str, stop_reason: str = "",
                  detail: dict | None = None) -> None:
        self._events.log(event(t, self.name, what, outcome, stop_reason, detail),
                         log_time=log_time_ns(t))

    def write(self, rec: np.ndarray, r0: int, r1: int) -> None:
        """Rows ``r0:r1`` of ``rec`` (columns of the layout), every topic's message per row."""
        if r1 <= r0:
            return
        times = [log_time_ns(t) for t in rec[r0:r1, 0].tolist()]
        for ch, (_, msgs) in zip(self._channels, self.layout.encode(rec, r0, r1)):
            log = ch.log
            for msg, ns in zip(msgs, times):
                log(msg, log_time=ns)
        t_last = float(rec[r1 - 1, 0])
        if np.isfinite(t_last):
            self.last_t = t_last

    def flush(self) -> None:
        pass

    def close(self, summary: dict | None = None) -> None:
        if not self._open:
            return
        self._open = False
        try:
            if summary is not None:
                from hil.recorder import _json_default, sanitize

                self.add_event(self.last_t, "stop", str(summary.get("outcome", "")),
                               str(summary.get("stop_reason", "")),
                               {"metrics": summary.get("metrics", {})})
                self.writer.write_metadata("run", {"run.json": json.dumps(
                    sanitize(summary), default=_json_default, allow_nan=False)})
        finally:
            self.writer.close()
            for ch in self._channels + [self._events]:
                ch.close()


def read_mcap(path: Path, want: set[str] | None, on_block=None) -> tuple[dict[str, np.ndarray], int, bool, list[str]]:
    """Read ``samples.mcap`` back into columns: (columns, rows, cut?, warnings).

    Messages are read in file order, topic by topic; the rows of a file cut short (no
    summary: the writer was killed) are those every topic holds. ``on_block(cols)`` gets the
    columns a block of :data:`READ_BLOCK` rows at a time (for streamed decimation); without
    it the whole columns are returned.
    """
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    warnings: list[str] = []
    pending: dict[str, list[dict]] = {}
    topic_cols: dict[str, list[str]] = {}
    parts: dict[str, list[np.ndarray]] = {}
    rows = 0
    cut = False
    finished = False

    def emit(final: bool) -> None:
        nonlocal rows
        if not pending:
            return
        n = min(len(v) for v in pending.values())
        if n == 0 or (not final and n < READ_BLOCK):
            return
        block: dict[str, np.ndarray] = {}
        for topic, msgs in pending.items():
            take, pending[topic] = msgs[:n], msgs[n:]
            for c in topic_cols[topic]:
                if (want is None or c in want) and c not in block:
                    block[c] = np.array([m.get(c) for m in take], dtype=float)
        rows += n
        if on_block is not None:
            on_block(block)
        else:
            for c, v in block.items():
                parts.setdefault(c, []).append(v)

    with open(path, "rb") as fh:
        try:
            for _schema, channel, message in NonSeekingReader(fh).iter_messages(
                    log_time_order=False):
                if channel.topic == EVENTS_TOPIC:
                    continue
                msg = json.loads(message.data)
                if channel.topic not in topic_cols:
                    topic_cols[channel.topic] = list(msg)
                    pending[channel.topic] = []
                pending[channel.topic].append(msg)
                if len(pending[channel.topic]) >= 2 * READ_BLOCK:
                    emit(False)
            finished = True
        except (McapError, EOFError, ValueError, OSError) as exc:
            cut = True
            warnings.append(f"{path}: ends before its summary ({type(exc).__name__}: "
                            f"{str(exc)[:80]}): the chunks before it are read")
    emit(True)
    if not finished and not rows and not topic_cols:
        from hil.recorder import RecordingError

        raise RecordingError(f"{path}: no readable MCAP messages (not an MCAP recording, or "
                             f"killed before its first chunk was written)")
    cols = {c: np.concatenate(v) for c, v in parts.items()} if on_block is None else {}
    return cols, rows, cut, warnings
