description: "Thesis 8: position reaching: sine, then hold after 3 s, self-correcting Smith (0.2 s round trip, from 0.18 s)"
include: ../drives/direct-thesis-motor.yaml
name: thesis8-position-reaching
duration_s: 10.0
sample_time_s: 0.001
trajectory: {kind: sine_then_hold, amplitude_m: 0.01, frequency_hz: 0.5, hold_after_s: 3.0}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller: {kind: smith_adaptive, smith_delay_s: 0.18, mass_kg: 0.5, kp: 900.0, kv: 60.0}
estimator:
  window_s: 0.12
  max_lag_s: 0.45
  excitation_N: 0.05
