description: "Bilateral 9i: smith_tdpa on a 20000 N/m wall under the Wi-Fi congestion trace"
include: bilateral5d-self-correcting-trace.yaml
name: bilateral9i-smith-tdpa-stiff-trace
environment: {stiffness_N_per_m: 20000.0}
bilateral:
  compensation: smith_tdpa
