# The thesis's linear motor as the virtual servo, over a pseudo-terminal (serial protocol,
# docs/serial-protocol.md). Same plant, robot side and limits as direct-thesis-motor.yaml (included),
# so a run over the pty gives the direct backend's results up to the per-mille force resolution.
#
#   terminal 1:  hil servo configs/drives/virtual-servo-pty.yaml
#                -> prints "servo pty /dev/pts/N"
#   terminal 2:  hil run SCENARIO --drive configs/drives/virtual-servo-pty.yaml \
#                    --set drive.port=/dev/pts/N
#
# drive.port means two things, by side:
#   servo (hil servo):  "pty" = create a new pty and print its slave path.
#   master (hil run):   the path or pyserial URL to open; "pty" is refused there, so the path the
#                       servo printed must be given at run time with --set drive.port=/dev/pts/N.
include: direct-thesis-motor.yaml

drive:
  kind: serial
  port: pty
  baudrate: 1000000            # ignored by a pty (no line rate), kept for a real line
  rated_force_N: 100.0         # 0x6076 (per-mille base); the master checks it against the drive
  counts_per_m: 1.0e6          # encoder counts per metre (1 um per count, as the plant's encoder)
  feedback_timeout_s: 0.05     # per-cycle wait for FEEDBACK; then the cycle is not fresh
  heartbeat_period_s: 0.1      # 0x1017 written to the drive
  heartbeat_timeout_s: 0.35    # no HEARTBEAT for this long: "drive stopped answering"
  sdo_timeout_s: 0.5           # HELLO / one parameter request, total wait
