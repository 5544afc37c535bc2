# Bilateral sweep: the four-channel architecture, every compensation against constant and
# varying round trips and three walls, the operator probing the wall in the hold (0.5 mm at
# 1 Hz) so that the felt stiffness is measured. Metrics on recorded truth (docs/bilateral.md
# "Metrics"): force tracking (felt force against the wall's true force, best shift), felt
# stiffness against the wall's, position tracking. 5 x 4 x 3 = 60 sessions of 8 s.
# The gains are the base scenario's (Kp 8100, Kv 40: a damping ratio of 0.22); for gains by a
# stated rule and each method tuned alike, see bench/bilateral_fair.py.
name: bilateral-compensation-vs-delay
description: "Four-channel bilateral control: which compensation tracks force and renders the wall, per round trip and wall"
base: ../scenarios/bilateral5a-self-correcting-constant.yaml
set:
  operator.probe: {amplitude_m: 0.0005, frequency_hz: 1.0}
grid:
  compensation:
    none: {bilateral.compensation: none}
    cdob: {bilateral.compensation: cdob}
    smith-0.2: {bilateral.compensation: smith, bilateral.smith_delay_s: 0.2}
    smith-correlation: {bilateral.compensation: smith_adaptive, bilateral.delay_source: correlation}
    smith-echo: {bilateral.compensation: smith_adaptive, bilateral.delay_source: echo}
  delay:
    const-0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
    const-0.2: {link.round_trip: {kind: constant, delay_s: 0.2}}
    const-0.3: {link.round_trip: {kind: constant, delay_s: 0.3}}
    sine-0.2+-0.05: {link.round_trip: {kind: sine, offset_s: 0.2, amplitude_s: 0.05, frequency_hz: 0.1591549430918953}}
  environment.stiffness_N_per_m: [1000.0, 5000.0, 20000.0]
plots:
  - {metric: force_tracking_rms_N, x: delay, y: compensation, where: {environment.stiffness_N_per_m: 5000.0}}
  - {metric: felt_stiffness_error, x: delay, y: compensation, log: false, where: {environment.stiffness_N_per_m: 5000.0}}
  - {metric: force_tracking_rms_N, x: environment.stiffness_N_per_m, y: compensation, where: {delay: sine-0.2+-0.05}}
  - {metric: position_tracking_rms_m, x: delay, y: compensation, where: {environment.stiffness_N_per_m: 5000.0}}
