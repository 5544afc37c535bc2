description: "Thesis 4: communication disturbance observer: tracks without knowing the delay"
include: ../drives/direct-thesis-motor.yaml
name: thesis4-cdob
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller:
  kind: cdob
  cdob_cutoff_rad_s: 100.0
  mass_kg: 0.5
  kp: 900.0
  kv: 60.0
