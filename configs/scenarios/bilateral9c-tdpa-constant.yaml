description: "Bilateral 9c: four-channel under a constant 0.2 s round trip inside the time-domain passivity approach (time-delay power network: observers on both motor ports, input energy in the packets, impedance-type controllers), no delay estimate, no wall model"
include: bilateral2-none-constant.yaml
name: bilateral9c-tdpa-constant
bilateral:
  compensation: tdpa
