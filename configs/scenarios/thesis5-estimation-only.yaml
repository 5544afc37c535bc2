description: "Thesis 5: Smith predictor set to the true 0.2 s, estimator observing (its estimate is recorded, not used)"
include: ../drives/direct-thesis-motor.yaml
name: thesis5-estimation-only
duration_s: 20.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
link:
  round_trip: {kind: constant, delay_s: 0.2}
controller: {kind: smith, smith_delay_s: 0.2, mass_kg: 0.5, kp: 900.0, kv: 60.0}
estimator: {observe: true, window_s: 0.3, max_lag_s: 0.5}
