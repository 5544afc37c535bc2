description: "Thesis 7: self-correcting Smith predictor under a sinusoidal round trip 0.2 + 0.05 sin(t) s"
include: ../drives/direct-thesis-motor.yaml
name: thesis7-self-correcting-sine
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: sine, offset_s: 0.2, amplitude_s: 0.05, frequency_hz: 0.1591549430918953}
controller: {kind: smith_adaptive, smith_delay_s: 0.2, mass_kg: 0.5, kp: 900.0, kv: 60.0}
estimator:
  window_s: 0.12          # short window: a window estimates the delay ~W/2 ago
  max_lag_s: 0.45
  excitation_N: 0.05      # small white dither: persistent excitation for the correlation
