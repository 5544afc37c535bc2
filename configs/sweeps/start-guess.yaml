# The self-correcting Smith from any start guess (issue: a safe start before the first
# estimate). The results matrix's self-correcting Smith (correlation estimate, the matrix's
# estimator settings, 0.02 N plant force noise) on six round trips, started from twelve
# guesses of 0.0125-1.2 s (each row covers 0.25x-4x of its first round trip: 0.05 s
# 0.0125-0.2, 0.1 s 0.025-0.4, 0.2 s 0.05-0.8, 0.3 s 0.075-1.2; the step starts at 0.1 s, the
# wifi trace near 0.19 s), with controller.safe_start none (the Smith from the guess at once)
# and cdob (the CDOB until the estimate is confirmed, the default).
# 6 round trips x 12 guesses x 2 modes = 144 sessions of 20 s. bench/start_guess.py prints the
# same per factor of the true round trip.
name: start-guess
description: "Self-correcting Smith (correlation): start guess against round trip, with and without the safe start"
base: ../scenarios/thesis4-cdob.yaml
set:
  duration_s: 20.0
  seed: 1
  plant.force_noise_N: 0.02
  controller.kind: smith_adaptive
  controller.delay_source: correlation
  controller.history_s: 1.5
  estimator: {window_s: 0.12, max_lag_s: 0.45, excitation_N: 0.05}
grid:
  controller.safe_start: [none, cdob]
  delay:
    const-0.05: {link.round_trip: {kind: constant, delay_s: 0.05}}
    const-0.1: {link.round_trip: {kind: constant, delay_s: 0.1}}
    const-0.2: {link.round_trip: {kind: constant, delay_s: 0.2}}
    const-0.3: {link.round_trip: {kind: constant, delay_s: 0.3}}
    step-0.1-0.2: {link.round_trip: {kind: step, delay_s: 0.1, after_s: 0.2, step_time_s: 8.0}}
    trace-wifi: {link.round_trip: {kind: trace, file: ../traces/wifi-congestion.csv}}
  controller.smith_delay_s: [0.0125, 0.025, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 0.8, 1.2]
plots:
  - {metric: tracking_rms_shifted_m, x: controller.smith_delay_s, y: delay, where: {controller.safe_start: none}}
  - {metric: tracking_rms_shifted_m, x: controller.smith_delay_s, y: delay, where: {controller.safe_start: cdob}}
