description: "Bilateral 8b: remote force control (5 N against a 5000 N/m wall at 8 mm) under a constant 0.2 s round trip, fixed Smith predictor set wrong (0.15 s), environment model as in bilateral 8"
name: bilateral8b-force-smith-wrong
duration_s: 10.0
sample_time_s: 0.001
seed: 13
drives: {master: ../drives/direct-thesis-motor.yaml, slave: ../drives/direct-thesis-motor.yaml}
operator: {kind: none}
environment: {enabled: true, position_m: 0.008, stiffness_N_per_m: 5000.0, damping_Ns_per_m: 20.0, side: 1}
bilateral:
  architecture: force
  compensation: smith
  smith_delay_s: 0.15
  prior_stiffness_N_per_m: 4000.0
  prior_position_m: 0.007
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
  kf: 0.5
  force_damping_1_s: 60.0
  force_reference: {f_ref_N: 5.0, ramp_start_s: 0.5, ramp_s: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
