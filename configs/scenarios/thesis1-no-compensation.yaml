description: "Thesis 1: PD under a 0.2 s round trip, no compensation: unstable (ends in a safety stop)"
include: ../drives/direct-thesis-motor.yaml
name: thesis1-no-compensation
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller:
  kind: none
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
