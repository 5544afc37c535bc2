description: "Bilateral 9g: the self-correcting Smith with the safe start, started at 0.05 s against a true 0.2 s round trip (without the safe start: a safety stop): passive until the first valid estimate, the RLS gated and reset after the wrong-delay transient"
include: bilateral5a-self-correcting-constant.yaml
name: bilateral9g-safe-start-short-guess
bilateral:
  compensation: smith_adaptive
  safe_start: true
  smith_delay_s: 0.05
