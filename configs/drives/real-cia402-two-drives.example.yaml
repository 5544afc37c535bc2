# Two real CiA 402 servo drives in cyclic synchronous torque mode (CST, 0x6060 = 10) on ONE
# SocketCAN bus: the master and the slave axis of a bilateral set-up (docs/bilateral.md,
# "Backends"). A bilateral scenario names one drive file per axis, so this file is the MASTER's
# and the slave's is a second, short file that includes this one and changes what differs:
#
#   my-slave-drive.yaml:
#     include: real-cia402-two-drives.example.yaml
#     drive:
#       node_id: 2                     # FILL IN: the slave drive's node id (not the master's)
#       # eds, rated_force_N, counts_per_m: only if the slave is another model
#     robot: {mass_kg: 0.5}            # FILL IN: the slave axis's own identification
#     safety: {min_position_m: -0.04, max_position_m: 0.04, force_limit_N: 30.0}
#
#   hil run bilateral1-no-delay --realtime \
#       --set drives.master=/path/to/my-master-drive.yaml \
#       --set drives.slave=/path/to/my-slave-drive.yaml
#
# Keep the drive.bus section identical in both files (the include does that): two drive files
# with equal drive.bus sections share one socket, one canopen Network and one SYNC per cycle;
# the session refuses the same bus named with other settings, and one node id twice (both
# naming drives.slave). Each node gets exactly one SYNC per cycle and the TPDOs of each node go
# to its own drive (COB-ID 0x180/0x280/0x380 + node id). The environment (what the slave
# touches) is the real world here: leave the scenario's `environment` disabled, or set it to the
# object you press on for the metrics.
#
# First, per drive: hil probe my-master-drive.yaml; hil probe my-slave-drive.yaml;
# hil identify ... --force-limit 5 (docs/real-hardware.md). Both drives must be wired to the same
# CAN bus (one 120-ohm terminator at each end) and have distinct node ids.
drive:
  kind: canopen
  bus:                               # the ONE bus of both drives
    interface: socketcan             # FILL IN: socketcan (pcan, kvaser, ... work the same way)
    channel: can0                    # FILL IN: the interface both drives are on
    bitrate: 1000000                 # FILL IN: the bus bitrate
  node_id: 1                         # FILL IN: the master drive's node id
  eds: my-drive.eds                  # FILL IN: the vendor's EDS (relative to this file)
  rated_force_N: 100.0               # FILL IN: 0x6076 rated torque, as force [N] (linear motor)
  counts_per_m: 1.0e6                # FILL IN: encoder counts per metre (0x6064 scaling)
  heartbeat_period_s: 0.05           # written to 0x1017 of each drive
  heartbeat_timeout_s: 0.2           # no heartbeat this long -> both axes stop
  sdo_timeout_s: 0.5
  # real time: both nodes' TPDOs must be in within this after the one SYNC; a bilateral run
  # caps it at 40 % of the period
  feedback_timeout_s: 0.0004
  sync_counter: true                 # SYNC with the CiA 301 counter (if the drives accept it)
  pdo: auto                          # write the PDO mapping the session needs (keep: the drive's)
  restore_pdo: true                  # and put the drive's own mapping back on exit
  sdo:                               # written in order at set-up, before NMT start
    - {index: 0x6072, subindex: 0, value: 1000}   # max torque, per mille of rated

robot:
  mass_kg: 0.5                       # FILL IN: moving mass [kg] for the DOB (master axis)
  velocity_cutoff_rad_s: 300.0
  dob: true
  dob_cutoff_rad_s: 300.0
  rfob: {bias_force_N: 0.0, viscous_Ns_per_m: 0.0}   # FILL IN: from hil identify (identify.yaml)

safety:
  min_position_m: -0.04              # FILL IN: soft limits inside the mechanical stroke
  max_position_m: 0.04
  force_limit_N: 30.0
  watchdog_cycles: 10
  following_error_m: 0.01
