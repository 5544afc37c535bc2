# The thesis's linear motor, simulated in-process (no bus): 0.5 kg, 0.1 m stroke, encoder,
# a permanent-magnet bias force present even at idle.
drive:
  kind: direct
  rated_force_N: 100.0
  counts_per_m: 1.0e6

plant:
  mass_kg: 0.5
  viscous_Ns_per_m: 2.0
  bias_force_N: 1.5
  bias_ripple_N: 0.3
  bias_ripple_period_m: 0.02
  force_limit_N: 100.0
  encoder_resolution_m: 1.0e-6
  substeps: 4

robot:
  mass_kg: 0.5
  velocity_cutoff_rad_s: 300.0
  dob: true
  dob_cutoff_rad_s: 300.0
  rfob:                      # identified bias and friction, removed from the DOB estimate
    bias_force_N: 1.5
    bias_ripple_N: 0.3
    bias_ripple_period_m: 0.02
    viscous_Ns_per_m: 2.0

safety:
  min_position_m: -0.05      # 0.1 m stroke, centred
  max_position_m: 0.05
  force_limit_N: 50.0
