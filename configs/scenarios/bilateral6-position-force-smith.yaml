description: "Bilateral 6: position-force bilateral control, self-correcting Smith (slave model with its DOB against the environment identified online), constant 0.2 s round trip; Kf 0.5 and 40 1/s master damping, stable without delay"
name: bilateral6-position-force-smith
duration_s: 8.0
sample_time_s: 0.001
seed: 8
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
  architecture: position_force
  compensation: smith_adaptive
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
  kf: 0.5
  smith_delay_s: 0.2
  master_damping_1_s: 40.0
link:
  round_trip: {kind: constant, delay_s: 0.2}
estimator: {window_s: 0.3, max_lag_s: 0.5, min_variance: 1.0e-12}
