description: "Bilateral 9a: wave variables (Niemeyer & Slotine) on the four-channel scenario's operator, wall and gains under a constant 0.2 s round trip: b = Mn Kv (20 N s/m), the slave a PD impedance (Ks = Mn Kp), no DOB inside the port"
include: bilateral2-none-constant.yaml
name: bilateral9a-wave-constant
bilateral:
  compensation: wave
