description: "Thesis 3: Smith predictor set to 0.18 s against a true 0.2 s: diverges (safety stop)"
include: ../drives/direct-thesis-motor.yaml
name: thesis3-smith-wrong-delay
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller:
  kind: smith
  smith_delay_s: 0.18
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
