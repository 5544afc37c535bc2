"""Impairment on top of a real transport: emulated delay, jitter and loss at a receiver.

Each datagram the transport delivers enters one of today's delay lines
(:class:`hil._cycle.DelayLine`) at its arrival cycle's time, with the emulated delay of the
delay profile (and the seeded jitter and loss of the link config); the node takes the newest
packet the line has delivered by its cycle's time. So a study on one computer still sees the
profile's delay, and the round trip the echo measures is the emulated part plus the real one.
With no delay, jitter or loss configured, a packet passes in the cycle it arrived.
"""
from __future__ import annotations

import math

import numpy as np

from hil._cycle import DelayLine
from hil.link.transport import Arrival

#: the stamps kept beside a payload: sequence, send time [s, sender's clock], echo sequence,
#: echo held [s], arrival time [s, receiver's clock]
STAMPS = 5


class Impairment:
    """The impairment layer of one direction, at its receiver. ``width``: payload fields."""

    def __init__(self, width: int, sample_time_s: float, max_delay_s: float,
                 jitter_s: float = 0.0, loss_probability: float = 0.0, seed: int = 0) -> None:
        capacity = int(math.ceil((max_delay_s + 6.0 * jitter_s) / sample_time_s)) + 8
        self.width = width
        self.line = DelayLine(capacity, STAMPS + width, jitter_s, loss_probability, seed)
        self._row = np.zeros(STAMPS + width)

    def push(self, t_s: float, delay_s: float, arrival: Arrival, payload: tuple) -> None:
        """A datagram arrived in the cycle at ``t_s`` [s, receiver's cycle time]: it is
        delivered ``delay_s`` [s] (+ jitter) later, unless lost."""
        d = arrival.datagram
        row = self._row
        row[0] = d.seq
        row[1] = d.send_time_s
        row[2] = d.echo_seq
        row[3] = d.echo_held_s
        row[4] = arrival.arrival_s
        row[STAMPS:] = payload[:self.width]
        self.line.py_push(d.seq, t_s, delay_s, row)

    def receive(self, t_s: float) -> np.ndarray | None:
        """The newest packet delivered by ``t_s`` [s] (stamps then payload), or None."""
        if self.line.py_receive(t_s):
            return np.asarray(self.line.out)
        return None

    def stats(self) -> dict:
        """What the emulation itself lost or dropped (run.json ``link.impairment``)."""
        ln = self.line
        return {"sent": ln.sent, "lost": ln.lost, "dropped_reordered": ln.dropped,
                "delivered": ln.delivered, "overflow": ln.overflow}
