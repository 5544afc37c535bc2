# The master axis of a bilateral set-up over two serial links: the thesis's linear motor as the
# virtual servo on a loopback TCP byte stream (serial protocol, docs/serial-protocol.md), the
# slave on its own port (virtual-servo-tcp-slave.yaml). Same plant, robot side and limits as
# direct-thesis-motor.yaml (included), so a bilateral run over the two links gives the direct
# backend's results up to the per-mille force resolution (docs/bilateral.md).
#
#   terminal 1:  hil servo configs/drives/virtual-servo-tcp-master.yaml
#   terminal 2:  hil servo configs/drives/virtual-servo-tcp-slave.yaml
#   terminal 3:  hil run bilateral1-no-delay \
#                    --set drives.master=../drives/virtual-servo-tcp-master.yaml \
#                    --set drives.slave=../drives/virtual-servo-tcp-slave.yaml
#
# (drives.* are relative to the scenario's folder.) Each drive file names its own port; two
# drive files naming one port are refused (drives.slave).
include: direct-thesis-motor.yaml

drive:
  kind: serial
  port: "socket://127.0.0.1:29541"
  baudrate: 1000000            # ignored by socket://
  rated_force_N: 100.0         # 0x6076 (per-mille base); the master checks it against the drive
  counts_per_m: 1.0e6          # encoder counts per metre
  feedback_timeout_s: 0.05     # per-cycle wait for FEEDBACK; then the cycle is not fresh
  heartbeat_period_s: 0.1      # 0x1017 written to the drive
  heartbeat_timeout_s: 0.35    # no HEARTBEAT for this long: "drive stopped answering"
  sdo_timeout_s: 0.5           # HELLO / one parameter request, total wait
