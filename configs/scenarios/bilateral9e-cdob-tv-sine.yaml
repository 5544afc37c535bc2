description: "Bilateral 9e: the bilateral cdob_tv (the CDOB's corrections high-passed twice at 0.3 rad/s) under 0.2 + 0.05 sin t s"
include: bilateral5b-self-correcting-sine.yaml
name: bilateral9e-cdob-tv-sine
bilateral:
  compensation: cdob_tv
