description: "Bilateral 4: four-channel bilateral control under a constant 0.2 s round trip, fixed Smith predictor set right (0.2 s)"
name: bilateral4-smith-right
duration_s: 8.0
sample_time_s: 0.001
seed: 4
drives: {master: ../drives/direct-thesis-motor.yaml, slave: ../drives/direct-thesis-motor.yaml}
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
  compensation: smith
  mass_kg: 0.5
  kp: 8100.0
  kv: 40.0
  kf: 1.0
  smith_delay_s: 0.2
link:
  round_trip: {kind: constant, delay_s: 0.2}
