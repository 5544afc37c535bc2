description: "Thesis 2: Smith predictor set to the true 0.2 s round trip: tracks"
include: ../drives/direct-thesis-motor.yaml
name: thesis2-smith-right-delay
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller:
  kind: smith
  smith_delay_s: 0.2
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
