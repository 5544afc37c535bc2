# The slave axis of a bilateral set-up over CANopen: the thesis's linear motor as the virtual
# servo, CiA 402 node 6 on an in-process `hilsync` bus started by the session itself. The master
# (virtual-servo-inprocess-master.yaml) is node 5 on the SAME bus: the two drive files have equal
# drive.bus sections, so the session shares one bus, one canopen Network and one SYNC per cycle
# between them (docs/bilateral.md, "Backends"). Same plant, robot side and limits as
# direct-thesis-motor.yaml (included).
#
#   hil run bilateral1-no-delay-canopen
#   hil run bilateral1-no-delay \
#       --set drives.master=../drives/virtual-servo-inprocess-master.yaml \
#       --set drives.slave=../drives/virtual-servo-inprocess-slave.yaml
include: direct-thesis-motor.yaml
drive:
  kind: canopen
  virtual_servo: inprocess     # this drive's node runs in the session's process
  bus: {interface: hilsync, channel: smith-hil-bilateral}   # equal in both files: one bus
  node_id: 6
  eds: ../../virtual_servo/virtual_servo.eds   # the virtual servo's object dictionary
  rated_force_N: 50.0          # 0x6076: per-mille base (0.05 N steps); 0x6072 1000 = 50 N max
  counts_per_m: 1.0e6          # 1 um encoder
  heartbeat_period_s: 0.1      # 0x1017 on the drive
  heartbeat_timeout_s: 0.5     # consumer: no heartbeat this long -> the session stops
  feedback_timeout_s: 0.5      # lockstep: wait this long for the cycle's TPDOs
  sync_counter: true           # SYNC carries the CiA 301 counter: missed cycles are seen
