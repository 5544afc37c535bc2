# The results matrix at more than one gain pair: does the ranking of the compensations hold when
# the PD gains change? The gains by the rule the bilateral benchmark states (docs/bilateral.md,
# "Each method tuned alike"): Kp = wn^2, Kv = 2 zeta wn, wn in {10, 20, 30} rad/s (at or below
# the lowest observer cut-off / 3: the CDOB's 100 rad/s), zeta in {0.5, 0.7, 1}; thesis4's pair
# (900, 60) is wn 30, zeta 1. Every compensation keeps the settings of the matrix
# (compensation-vs-delay.yaml) at every gain pair: no method is retuned for a pair.
# The round trips: the matrix's constant 0.1, 0.2 and 0.4 s, its sines 0.2 +- 0.05 and
# 0.3 +- 0.1, the step up 0.1 -> 0.2 and the wifi trace; no jitter; three seeds.
# 6 compensations x 9 gain pairs x 7 round trips x 3 seeds = 1134 sessions of 20 s.
#   hil sweep configs/sweeps/compensation-vs-gains.yaml --out runs/sweeps/compensation-vs-gains
name: compensation-vs-gains
description: "The compensations against the round trip at nine PD gain pairs (wn 10-30 rad/s, zeta 0.5-1)"
base: ../scenarios/thesis4-cdob.yaml
set:
  duration_s: 20.0
  plant.force_noise_N: 0.02
grid:
  compensation:
    none: {controller.kind: none}
    smith-0.2: {controller.kind: smith, controller.smith_delay_s: 0.2}
    cdob: {controller.kind: cdob}
    cdob_tv: {controller.kind: cdob_tv}
    adaptive-corr:
      controller.kind: smith_adaptive
      controller.delay_source: correlation
      controller.smith_delay_s: 0.2
      estimator: {window_s: 0.12, max_lag_s: 0.45, excitation_N: 0.05}
    adaptive-echo:
      controller.kind: smith_adaptive
      controller.delay_source: echo
      controller.smith_delay_s: 0.2
  gains:
    wn10-z0.5: {controller.kp: 100.0, controller.kv: 10.0}
    wn10-z0.7: {controller.kp: 100.0, controller.kv: 14.0}
    wn10-z1: {controller.kp: 100.0, controller.kv: 20.0}
    wn20-z0.5: {controller.kp: 400.0, controller.kv: 20.0}
    wn20-z0.7: {controller.kp: 400.0, controller.kv: 28.0}
    wn20-z1: {controller.kp: 400.0, controller.kv: 40.0}
    wn30-z0.5: {controller.kp: 900.0, controller.kv: 30.0}
    wn30-z0.7: {controller.kp: 900.0, controller.kv: 42.0}
    wn30-z1: {controller.kp: 900.0, controller.kv: 60.0}
  delay:
    const-0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
    const-0.2: {link.round_trip: {kind: constant, delay_s: 0.2}}
    const-0.4: {link.round_trip: {kind: constant, delay_s: 0.4}}
    sine-0.2+-0.05: {link.round_trip: {kind: sine, offset_s: 0.2, amplitude_s: 0.05, frequency_hz: 0.1591549430918953}}
    sine-0.3+-0.1: {link.round_trip: {kind: sine, offset_s: 0.3, amplitude_s: 0.1, frequency_hz: 0.1591549430918953}}
    step-0.1-0.2: {link.round_trip: {kind: step, delay_s: 0.1, after_s: 0.2, step_time_s: 8.0}}
    trace-wifi: {link.round_trip: {kind: trace, file: ../traces/wifi-congestion.csv}}
  seed: [1, 2, 3]
plots:
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn10-z0.5}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn10-z0.7}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn10-z1}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn20-z0.5}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn20-z0.7}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn20-z1}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn30-z0.5}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn30-z0.7}}
  - {metric: tracking_rms_shifted_m, x: delay, y: compensation, where: {gains: wn30-z1}}
