# The slave axis of a bilateral set-up over two serial links (see virtual-servo-tcp-master.yaml):
# the same motor as the virtual servo on its own loopback TCP port, with the wall of the
# bilateral scenarios in its plant. The servo process builds its plant from this file, not
# from the scenario: for another environment start it with the scenario's values, e.g.
#   hil servo configs/drives/virtual-servo-tcp-slave.yaml --set plant.contact.position_m=0.01
# (the session takes the scenario's environment section as the truth for its metrics).
include: direct-thesis-motor.yaml

drive:
  kind: serial
  port: "socket://127.0.0.1:29542"
  baudrate: 1000000            # ignored by socket://
  rated_force_N: 100.0         # 0x6076 (per-mille base); the master checks it against the drive
  counts_per_m: 1.0e6          # encoder counts per metre
  feedback_timeout_s: 0.05     # per-cycle wait for FEEDBACK; then the cycle is not fresh
  heartbeat_period_s: 0.1      # 0x1017 written to the drive
  heartbeat_timeout_s: 0.35    # no HEARTBEAT for this long: "drive stopped answering"
  sdo_timeout_s: 0.5           # HELLO / one parameter request, total wait

plant:
  contact:                     # the bilateral scenarios' wall (environment: in bilateral1..6)
    enabled: true
    position_m: 0.008
    stiffness_N_per_m: 5000.0
    damping_Ns_per_m: 20.0
    side: 1
