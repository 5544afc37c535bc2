# The slave axis of a bilateral set-up over CANopen on SocketCAN vcan0 (Linux with the vcan
# module: sudo modprobe vcan; sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0):
# CiA 402 node 6; the master (virtual-servo-vcan-master.yaml) is node 5 on the SAME interface
# (equal drive.bus sections: the session opens one socket for both, one canopen Network, one
# SYNC per cycle). One servo process serves both nodes:
#
#   terminal 1:  hil servo configs/drives/virtual-servo-vcan-master.yaml \
#                    configs/drives/virtual-servo-vcan-slave.yaml
#   terminal 2:  hil run bilateral1-no-delay \
#                    --set drives.master=../drives/virtual-servo-vcan-master.yaml \
#                    --set drives.slave=../drives/virtual-servo-vcan-slave.yaml
#
# The servo process gives each node the plant of its file (the slave's has the scenarios' wall).
# Same plant, robot side and limits as direct-thesis-motor.yaml (included).
include: direct-thesis-motor.yaml
drive:
  kind: canopen
  bus: {interface: socketcan, channel: vcan0}
  node_id: 6
  eds: ../../virtual_servo/virtual_servo.eds   # the virtual servo's object dictionary
  rated_force_N: 50.0          # 0x6076: per-mille base (0.05 N steps); 0x6072 1000 = 50 N max
  counts_per_m: 1.0e6
  heartbeat_period_s: 0.1
  heartbeat_timeout_s: 0.5
  feedback_timeout_s: 0.5
  sync_counter: true           # SYNC carries the CiA 301 counter: missed cycles are seen
plant:
  # the environment of the bilateral scenarios (the session's slave gets it from the scenario;
  # the servo process reads it here)
  contact: {enabled: true, position_m: 0.008, stiffness_N_per_m: 5000.0, damping_Ns_per_m: 20.0, side: 1}
