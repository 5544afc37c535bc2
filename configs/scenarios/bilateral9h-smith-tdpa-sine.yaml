description: "Bilateral 9h: smith_tdpa (the self-correcting Smith with the safe start inside an energy reservoir around the predicted channel) under 0.2 + 0.05 sin t s"
include: bilateral5b-self-correcting-sine.yaml
name: bilateral9h-smith-tdpa-sine
bilateral:
  compensation: smith_tdpa
