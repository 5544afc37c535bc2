description: "Bilateral 7b: remote force control (5 N against a 5000 N/m wall at 8 mm) under 0.2 + 0.05 sin t s round trip, CDOB (Natori et al. 2010) with the environment model identified online (RLS; a 4000 N/m prior at 7 mm until identified)"
name: bilateral7b-force-cdob
duration_s: 10.0
sample_time_s: 0.001
seed: 17
drives: {master: ../drives/direct-thesis-motor.yaml, slave: ../drives/direct-thesis-motor.yaml}
operator: {kind: none}
environment: {enabled: true, position_m: 0.008, stiffness_N_per_m: 5000.0, damping_Ns_per_m: 20.0, side: 1}
bilateral:
  architecture: force
  compensation: cdob
  prior_stiffness_N_per_m: 4000.0
  prior_position_m: 0.007
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
  kf: 0.5
  force_damping_1_s: 60.0
  force_reference: {f_ref_N: 5.0, ramp_start_s: 0.5, ramp_s: 0.5}
link:
  round_trip: {kind: sine, offset_s: 0.2, amplitude_s: 0.05, frequency_hz: 0.15915494309189535}
