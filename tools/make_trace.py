"""Generate configs/traces/wifi-congestion.csv: a synthetic but realistic delay trace.

Forward and backward one-way delays [s] at 10 ms spacing: a base of 90/100 ms, slow drift
(a seeded random walk, bounded), and a congestion episode that adds 60 ms for 3 s.
Run: python tools/make_trace.py  (deterministic; the CSV is committed).
"""
import numpy as np

rng = np.random.default_rng(20261212)
t = np.arange(0.0, 30.0 + 1e-9, 0.01)
walk = np.cumsum(rng.normal(0.0, 0.0006, t.size))
walk = 0.015 * np.tanh(walk / 0.015)
congestion = 0.06 * np.clip((t - 12.0) / 1.0, 0, 1) * np.clip((16.0 - t) / 1.0, 0, 1)
fwd = 0.090 + walk + congestion * 0.6
bwd = 0.100 + 0.5 * walk + congestion * 0.4
with open("configs/traces/wifi-congestion.csv", "w") as fh:
    fh.write("# synthetic trace from tools/make_trace.py: one-way delays in seconds\n")
    fh.write("t,forward,backward\n")
    for row in zip(t, fwd, bwd):
        fh.write("%.2f,%.5f,%.5f\n" % row)
