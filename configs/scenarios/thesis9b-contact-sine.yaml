description: "Thesis 9b: contact with a spring-damper object at 8 mm, round trip 0.2 + 0.05 sin(t) s, reaction-force estimation"
include: ../drives/direct-thesis-motor.yaml
name: thesis9b-contact-sine
duration_s: 12.0
sample_time_s: 0.001
trajectory: {kind: sine, amplitude_m: 0.01, frequency_hz: 0.5}
plant:
  contact: {enabled: true, position_m: 0.008, stiffness_N_per_m: 2000.0, damping_Ns_per_m: 20.0, side: 1}
link:
  round_trip: {kind: sine, offset_s: 0.2, amplitude_s: 0.05, frequency_hz: 0.1591549430918953}
controller: {kind: smith_adaptive, smith_delay_s: 0.2, mass_kg: 0.5, kp: 900.0, kv: 60.0}
estimator:
  window_s: 0.12
  max_lag_s: 0.45
  excitation_N: 0.05
  contact_threshold_N: 0.25  # no estimate while the RFOB reports contact (it corrupts d)
  accept_delay_s: 0.05       # estimates wait 50 ms; contact seen meanwhile discards them
