"""The link between the master and the robot side.

* :mod:`hil.link.profiles`: delay profiles (constant, step, sine, trace) over send time;
* :mod:`hil.link.emulated`: the emulated network, two delay lines inside the compiled cycle
  (lockstep, deterministic; the default ``link.transport: emulated``);
* :mod:`hil.link.transport`: the transport interface between two nodes (send the newest packet,
  take the newest arrived with its stamps; counters), :mod:`hil.link.udp` its UDP transport;
* :mod:`hil.link.protocol`: the datagrams (docs/link-protocol.md), their authentication and
  the replay window;
* :mod:`hil.link.impair`: delay profiles, jitter and loss applied at a receiver on top of any
  transport.

The names of the former ``hil.link`` module stay importable from here.
"""
from hil.link.emulated import BACKWARD_WIDTH, FORWARD_WIDTH, Link, build_link
from hil.link.profiles import _table, one_way_delays, profile_values

__all__ = ["BACKWARD_WIDTH", "FORWARD_WIDTH", "Link", "build_link", "one_way_delays",
           "profile_values", "_table"]
