description: "Bilateral 9d: position-force under a constant 0.2 s round trip inside the time-domain passivity approach"
include: bilateral6b-position-force-none.yaml
name: bilateral9d-tdpa-position-force
bilateral:
  compensation: tdpa
