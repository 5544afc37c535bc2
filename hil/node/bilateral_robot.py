"""The robot node of a split bilateral loop (``hil robot BILATERAL.yaml``): the slave drive,
its DOB/RFOB, the slave's half of the bilateral law (the architecture's slave law, the wave
port or the passivity controller on the slave's port, the environment RLS) and the robot's
safety, serving one master node (:mod:`hil.node.bilateral_master`) over a real link.

Everything but the cycle is :class:`hil.node.robot.RobotNode`'s: the handshake (the HELLO
names the bilateral architecture and carries the terms digest of the controller section,
:func:`hil.node.common.bilateral_terms`: a master with other gains or another compensation
is refused), the watchdog and its ramp, the ending (ramp, disable, BYE, robot.json).

Per cycle, in the order of the in-process cycle's slave side (:mod:`hil.bilateral._cycles`):
sample the slave drive; take the master's newest authenticated packet through the impairment
layer; the slave's stages (:meth:`hil.bilateral._cycles.SplitStages.slave_cycle`: the DOB/RFOB,
the slave's law on the packet, its passivity port, the backward packet); the backward packet
sent (BFEEDBACK, with the echo of the forward packet applied); the safety checks; the drive
command. While the master arms the link, the slave holds its idle force and its stages do not
run; its packets say so (``FB_ARMING``) and the master does not take them for the slave's.
The stages start in the cycle the master's first cycle command arrives (before the impairment
layer delays it), from the slave's state at cycle 0: until that command is delivered, the
slave's law runs on the master's initial values, as in one process.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from drivers.protocol.drive import Drive
from hil.bilateral._cycles import SplitStages
from hil.clock import RealtimeClock
from hil.link import protocol as P
from hil.link.impair import STAMPS
from hil.node.common import bilateral_terms, split_loop
from hil.node.robot import RobotNode, _MasterBye

#: robot.csv columns of the slave
SLAVE_COLUMNS = ("t", "x_s", "v_s", "f_applied", "f_dis", "f_hat_s", "f_env", "u_s",
                 "applied_seq", "command_age_cycles", "fresh", "slave_cycle")
FWD = P.BILATERAL_FWD
BWD = P.BILATERAL_BWD
#: the backward packet's fields the arming feedback sets (the rest 0: hil.bilateral._cycles)
B_X, B_T, B_ENERGY, B_STAMP = 0, 4, 9, 10


class BilateralRobotNode(RobotNode):
    """The robot node of a bilateral scenario: ``loaded`` (``hil.bilateral.LoadedBilateral``;
    its slave drive, the slave's sections and the controller), the rest as
    :class:`hil.node.robot.RobotNode`."""

    columns = SLAVE_COLUMNS

    def __init__(self, loaded, listen: str, psk: bytes = b"", *,
                 out_dir: str | Path | None = None, watchdog_cycles: int | None = None,
                 wait_s: float | None = None, drive: Drive | None = None,
                 handle_signals: bool = False) -> None:
        self.loaded = loaded
        self.architecture = P.BILATERAL_ARCHITECTURES[loaded.cfg.bilateral.architecture]
        self.terms = bilateral_terms(loaded)
        super().__init__(loaded.slave, listen, psk, out_dir=out_dir,
                         watchdog_cycles=watchdog_cycles, wait_s=wait_s, drive=drive,
                         handle_signals=handle_signals)

    def _robot_side(self):
        """The split loop's slave axis (its DOB/RFOB is the one the stages use)."""
        self.loop = split_loop(self.loaded, "slave", self.drive)
        self.stages = SplitStages(self.loop, "slave")
        return self.loop.s.robot

    def _cycles(self, clock: RealtimeClock) -> tuple[str, str, float]:
        ts, drive, transport, robot, st = self.ts, self.drive, self.transport, self.robot, \
            self.stages
        imp = self._impairment(FWD + 2)
        applied_seq = -1
        self._began = False
        delivered_at, applied_emulated = math.nan, 0.0
        bwd = st.bwd
        idle = np.zeros(BWD)
        idle[B_T] = idle[B_ENERGY] = idle[B_STAMP] = math.nan
        f, u_s, k, k0 = 0.0, math.nan, 0, -1
        self.slave_rows = 0  # cycles of the slave's stages recorded
        self._start_cycles()
        pending = [self.first_command]
        clock.start()
        try:
            while True:
                k = self._next_cycle(clock, k0 >= 0)
                t = k * ts
                fb = drive.sample()
                row = self._take_commands(t, k, imp, pending, P.Kind.BCOMMAND, FWD)
                pkt = None
                if row is not None:
                    applied_seq = int(row[0])
                    delivered_at = transport.clock()
                    applied_emulated = delivered_at - float(row[4])
                    if not int(row[STAMPS + FWD + 1]) & P.CMD_ARMING:
                        pkt = row[STAMPS:STAMPS + FWD]
                # the stages run from the arrival of the master's first cycle (its packet
                # delivered after its emulated delay, as in one process)
                armed = self._began
                age, stop = self._command_age(k)
                if stop:
                    drive.command(0.0)
                    return "safety_stop", stop, 0.0
                if armed:
                    if k0 < 0:
                        k0 = k  # the slave's stages start with the master's cycles
                    f = st.slave_cycle(k - k0, fb.position_m, pkt)
                    out = bwd
                else:
                    f = self.hold(fb.position_m)
                    robot.f_prev = f
                    idle[B_X] = fb.position_m
                    out = idle
                scale = self._ramp_scale(age)
                if scale < 1.0:
                    f *= scale
                    robot.f_prev = f  # the DOB sees the force applied
                status = (P.FB_ENABLED if drive.enabled else 0) | \
                    (P.FB_FRESH if fb.fresh else 0) | (0 if armed else P.FB_ARMING)
                held = transport.clock() - delivered_at if applied_seq >= 0 else 0.0
                transport.send(P.Kind.BFEEDBACK, (*out.tolist(), fb.contact_force_N,
                                                  applied_emulated, status),
                               echo_seq=applied_seq, echo_held_s=held)
                stop = self._safety(fb.position_m)
                if armed:
                    v_s, fh_s, u_s, f_dis = st.slave_values()
                    self.slave_rows += 1
                else:
                    v_s, fh_s, u_s, f_dis = 0.0, 0.0, math.nan, 0.0
                self._record_slave(t, fb, v_s, f, f_dis, fh_s, u_s, applied_seq, age / ts,
                                   k - k0 if armed else -1)
                if stop:
                    drive.command(0.0)
                    return "safety_stop", stop, 0.0
                if armed and not st.forces_finite:
                    drive.command(0.0)
                    return "safety_stop", "non-finite force (the slave's law)", 0.0
                drive.command(f)
        except _MasterBye as bye:
            self.figures["stale_command_cycles_max"] = self._stale_max
            return "completed", f"the master ended the session ({bye})", f
        finally:
            self.figures["slave_cycles"] = self.slave_rows
            self._end_cycles(k)

    def _on_command(self, payload: tuple) -> None:
        if not int(payload[FWD + 1]) & P.CMD_ARMING:
            self._began = True

    def _record_slave(self, t, fb, v_s, f, f_dis, fh_s, u_s, applied_seq, stale,
                      slave_cycle) -> None:
        """One robot.csv row; ``slave_cycle`` the cycle of the slave's stages, counted on this
        node's wall clock from the master's first cycle (its plant's time in periods: a missed
        deadline is skipped by the drive too); -1 while arming."""
        r = self._rows[self._nrows]
        r[:] = (t, fb.position_m, v_s, f, f_dis, fh_s, fb.contact_force_N, u_s, applied_seq,
                stale, 1.0 if fb.fresh else 0.0, slave_cycle)
        self._nrows += 1
        if self._nrows == len(self._rows):
            self._flush(keep_open=True)
