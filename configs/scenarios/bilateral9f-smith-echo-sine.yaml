description: "Bilateral 9f: the echo-fed Smith (the delay from the time stamp the slave echoes in every packet) under 0.2 + 0.05 sin t s"
include: bilateral5b-self-correcting-sine.yaml
name: bilateral9f-smith-echo-sine
bilateral:
  compensation: smith_echo
