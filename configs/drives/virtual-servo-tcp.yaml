# The thesis's linear motor as the virtual servo, over a loopback TCP byte stream (serial
# protocol, docs/serial-protocol.md; pyserial's socket:// URL on the master side). Same plant,
# robot side and limits as direct-thesis-motor.yaml (included).
#
#   terminal 1:  hil servo configs/drives/virtual-servo-tcp.yaml
#                -> prints "servo listening on 127.0.0.1:29540"
#   terminal 2:  hil run SCENARIO --drive configs/drives/virtual-servo-tcp.yaml
#
# drive.port is the same string on both sides:
#   servo (hil servo):  socket://HOST:PORT = listen there (loopback hosts only; one master at a
#                       time). PORT 0 = pick a free port and print it.
#   master (hil run):   socket://HOST:PORT = connect there. With PORT 0 on the servo side, give
#                       the printed port at run time: --set drive.port=socket://127.0.0.1:PORT
include: direct-thesis-motor.yaml

drive:
  kind: serial
  port: "socket://127.0.0.1:29540"
  baudrate: 1000000            # ignored by socket://
  rated_force_N: 100.0         # 0x6076 (per-mille base); the master checks it against the drive
  counts_per_m: 1.0e6          # encoder counts per metre
  feedback_timeout_s: 0.05     # per-cycle wait for FEEDBACK; then the cycle is not fresh
  heartbeat_period_s: 0.1      # 0x1017 written to the drive
  heartbeat_timeout_s: 0.35    # no HEARTBEAT for this long: "drive stopped answering"
  sdo_timeout_s: 0.5           # HELLO / one parameter request, total wait
