description: "Bilateral 1 over CANopen: the no-delay four-channel baseline with both axes as CiA 402 nodes 5 and 6 of the in-process virtual servo on one bus (one SYNC per cycle)"
name: bilateral1-no-delay-canopen
duration_s: 8.0
sample_time_s: 0.001
seed: 1
drives: {master: ../drives/virtual-servo-inprocess-master.yaml, slave: ../drives/virtual-servo-inprocess-slave.yaml}
operator:
  kind: scripted
  approach: {t_s: 1.0, x_m: 0.005}
  contact: {t_s: 2.0, x_m: 0.008}
  push: {t_s: 3.0, x_m: 0.014}
  hold: {t_s: 5.0, x_m: 0.014}
  release: {t_s: 6.0, x_m: 0.0}
  hand_stiffness_N_per_m: 1000.0
  hand_damping_Ns_per_m: 20.0
environment: {enabled: true, position_m: 0.008, stiffness_N_per_m: 5000.0, damping_Ns_per_m: 20.0, side: 1}
bilateral:
  architecture: four_channel
  compensation: none
  mass_kg: 0.5
  kp: 8100.0
  kv: 40.0
  kf: 1.0
link:
  round_trip: {kind: constant, delay_s: 0.0}
