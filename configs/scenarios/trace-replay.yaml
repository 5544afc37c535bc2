description: "Replay of a recorded-style delay trace (drift and a congestion episode), self-correcting Smith"
include: ../drives/direct-thesis-motor.yaml
name: trace-replay
duration_s: 30.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: trace, file: ../traces/wifi-congestion.csv}
controller: {kind: smith_adaptive, smith_delay_s: 0.19, mass_kg: 0.5, kp: 900.0, kv: 60.0}
estimator:
  window_s: 0.12
  max_lag_s: 0.45
  excitation_N: 0.05
