description: "Bilateral 5a: four-channel bilateral control, self-correcting Smith (correlation estimate of the echoed master velocity), constant 0.2 s, starting from 0.15 s"
name: bilateral5a-self-correcting-constant
duration_s: 8.0
sample_time_s: 0.001
seed: 5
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
  compensation: smith_adaptive
  mass_kg: 0.5
  kp: 8100.0
  kv: 40.0
  kf: 1.0
  delay_source: correlation
  smith_delay_s: 0.15
link:
  round_trip: {kind: constant, delay_s: 0.2}
estimator: {window_s: 0.3, max_lag_s: 0.5, min_variance: 1.0e-12}
