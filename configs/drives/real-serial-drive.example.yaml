# EXAMPLE - a real servo drive speaking the smith-hil serial protocol (docs/serial-protocol.md)
# on a UART / USB-CDC / RS-422 line. Copy this file, fill in every line marked FILL IN, and check
# the others. Then:   hil run SCENARIO --drive configs/drives/my-drive.yaml
#
# What the master does with it: opens drive.port, HELLO (protocol major version must match, the
# drive must list CST in 0x6502), writes 0x1006 (cycle = sample_time_s), 0x1017 (heartbeat) and
# 0x6060 = 10 (cyclic synchronous torque), reads 0x6061, 0x6076 and 0x6072, then walks the CiA 402
# state machine to OPERATION ENABLED with CYCLE_COMMAND controlwords.

sample_time_s: 0.001           # the drive's SYNC cycle (0x1006); its control loop must lock to it

drive:
  kind: serial
  port: /dev/ttyUSB0           # FILL IN: device path (prefer /dev/serial/by-id/...), or any
                               # pyserial URL (e.g. socket://192.168.0.10:5000 for a serial server)
  baudrate: 2000000            # FILL IN: the drive's line rate. At 1 kHz a cycle is 31 + 33 bytes
                               # (0.31 / 0.33 Mbit/s at 8N1): use >= 1 Mbaud for <= 50 % load
  rated_force_N: 200.0         # FILL IN: the drive's 0x6076 / 1000 (rated force [N]). The master
                               # refuses to run when it differs: every force is per mille of it
  counts_per_m: 1.0e6          # FILL IN: encoder counts per metre of travel (0x6064 scaling)
  feedback_timeout_s: 0.002    # per-cycle wait for FEEDBACK: ~2 x cycle; longer only wastes time
                               # when the drive is silent (the session stops after
                               # safety.watchdog_cycles non-fresh cycles = 50 x this)
  heartbeat_period_s: 0.1      # written to 0x1017
  heartbeat_timeout_s: 0.35    # > 3 x heartbeat_period_s
  sdo_timeout_s: 0.5           # HELLO / one parameter request (3 attempts within it)

robot:                         # FILL IN from an identification run of YOUR motor
  mass_kg: 0.5                 # nominal moving mass Mn [kg]
  velocity_cutoff_rad_s: 300.0
  dob: true
  dob_cutoff_rad_s: 300.0
  rfob:                        # identified bias and friction, removed from the DOB estimate
    bias_force_N: 0.0
    bias_ripple_N: 0.0
    bias_ripple_period_m: 0.02
    viscous_Ns_per_m: 0.0

safety:                        # FILL IN for your mechanics: leave margin before the end stops
  min_position_m: -0.04
  max_position_m: 0.04
  force_limit_N: 30.0          # commands are clamped here (and by the drive's 0x6072)
  watchdog_cycles: 20          # non-fresh cycles before a safety stop

# The plant: section is used only by the virtual servo and the direct backend; a real drive
# ignores it.
