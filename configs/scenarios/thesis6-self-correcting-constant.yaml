description: "Thesis 6: self-correcting Smith predictor, constant 0.2 s round trip, starting from 0.18 s"
include: ../drives/direct-thesis-motor.yaml
name: thesis6-self-correcting-constant
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller: {kind: smith_adaptive, smith_delay_s: 0.18, mass_kg: 0.5, kp: 900.0, kv: 60.0}
estimator:
  window_s: 0.12          # short window: a window estimates the delay ~W/2 ago
  max_lag_s: 0.45
  excitation_N: 0.05      # small white dither: persistent excitation for the correlation
