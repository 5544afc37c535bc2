"""The emulated transport: the two delay lines inside the compiled cycle (lockstep).

Profiles are evaluated at each packet's send time a block of cycles at a time
(:meth:`Link.delays`; the loop core keeps them in a table of a few blocks), so a run is
deterministic, the per-cycle cost is a table look-up and memory does not grow with the run.
Trace files are read once. Jitter and loss are seeded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil._cycle import DelayLine
from hil.config import LinkConfig
from hil.link.profiles import one_way_delays

FORWARD_WIDTH = 2  # u [N], sequence number
BACKWARD_WIDTH = 4  # x [m], v [m/s], f_ext_est [N], echo sequence number


@dataclass
class Link:
    """Both directions of the network and their base delay profiles."""

    forward: DelayLine
    backward: DelayLine
    config: LinkConfig
    #: trace files already read, by path
    tables: dict = field(default_factory=dict, repr=False)

    def delays(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward and backward base delays [s] at send times ``t`` [s]."""
        return one_way_delays(self.config, t, self.tables)

    def stats(self) -> dict:
        out = {}
        for name, line in (("forward", self.forward), ("backward", self.backward)):
            out[name] = {"sent": line.sent, "lost": line.lost, "dropped_reordered": line.dropped,
                         "delivered": line.delivered, "overflow": line.overflow}
        return out


def build_link(cfg: LinkConfig, sample_time_s: float, cycles: int, seed: int) -> Link:
    """The two delay lines of a run (``cycles`` is kept for callers; nothing is sized by it)."""
    capacity = int(math.ceil((cfg.max_delay_s + 6.0 * cfg.jitter_s) / sample_time_s)) + 8
    forward = DelayLine(capacity, FORWARD_WIDTH, cfg.jitter_s, cfg.loss_probability, seed * 2 + 1)
    backward = DelayLine(capacity, BACKWARD_WIDTH, cfg.jitter_s, cfg.loss_probability, seed * 2 + 2)
    return Link(forward, backward, cfg)
