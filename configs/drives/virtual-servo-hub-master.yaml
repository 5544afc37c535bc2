# The master axis of a bilateral set-up over CANopen through the loopback hub (socketcand
# protocol over TCP on 127.0.0.1): CiA 402 node 5; the slave (virtual-servo-hub-slave.yaml) is
# node 6 on the SAME bus (equal drive.bus sections: the session shares one connection, one
# canopen Network and one SYNC per cycle between them). One servo process serves both nodes:
#
#   terminal 1:  hil servo configs/drives/virtual-servo-hub-master.yaml \
#                    configs/drives/virtual-servo-hub-slave.yaml --hub
#   terminal 2:  hil run bilateral1-no-delay \
#                    --set drives.master=../drives/virtual-servo-hub-master.yaml \
#                    --set drives.slave=../drives/virtual-servo-hub-slave.yaml
#
# The servo process gives each node the plant of its file; the scenario's environment (the wall)
# is in the session's slave configuration only, so give the servo's slave file the same contact
# (plant.contact below) for a run against a wall. Same plant, robot side and limits as
# direct-thesis-motor.yaml (included).
include: direct-thesis-motor.yaml
drive:
  kind: canopen
  bus:
    interface: socketcand
    channel: can0
    options: {host: 127.0.0.1, port: 29537}
  node_id: 5
  eds: ../../virtual_servo/virtual_servo.eds   # the virtual servo's object dictionary
  rated_force_N: 50.0          # 0x6076: per-mille base (0.05 N steps); 0x6072 1000 = 50 N max
  counts_per_m: 1.0e6
  heartbeat_period_s: 0.1
  heartbeat_timeout_s: 0.5
  feedback_timeout_s: 0.5
  sync_counter: true           # SYNC carries the CiA 301 counter: missed cycles are seen
