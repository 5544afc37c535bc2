description: "Bilateral 9b: wave variables under 0.2 + 0.05 sin t s, the received waves rescaled by sqrt(1 - dT/dt) from the send stamps and bounded by the energy sent"
include: bilateral5b-self-correcting-sine.yaml
name: bilateral9b-wave-sine
bilateral:
  compensation: wave
