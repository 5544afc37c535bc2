"""Position references x_ref(t) [m] and v_ref(t) [m/s] at given times (the session asks for a
block of cycles at a time; the values do not depend on how the times are split), and the
contact surface's position and stiffness over time (the recording's truth)."""
from __future__ import annotations

import math

import numpy as np


def reference(cfg, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_ref [m] and v_ref [m/s] at times ``t`` [s] for a :class:`hil.config.TrajectoryConfig`."""
    t = np.asarray(t, dtype=float)
    w = 2.0 * math.pi * cfg.frequency_hz
    if cfg.kind == "hold":
        return np.full_like(t, cfg.offset_m), np.zeros_like(t)
    if cfg.kind == "step":
        x = np.where(t >= cfg.step_time_s, cfg.offset_m + cfg.amplitude_m, cfg.offset_m)
        return x, np.zeros_like(t)
    x = cfg.offset_m + cfg.amplitude_m * np.sin(w * t + cfg.phase_rad)
    v = cfg.amplitude_m * w * np.cos(w * t + cfg.phase_rad)
    if cfg.kind == "sine_then_hold":
        th = cfg.hold_after_s
        x_hold = cfg.offset_m + cfg.amplitude_m * math.sin(w * th + cfg.phase_rad)
        after = t >= th
        x = np.where(after, x_hold, x)
        v = np.where(after, 0.0, v)
    return x, v


def contact_profile(c, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The surface position [m] and stiffness [N/m] of a :class:`hil.config.ContactConfig`
    ``c`` at the times ``t`` [s], as the plant kernel (``virtual_servo.Plant``) evaluates them each period (the
    recording's truth: penetration against the surface where it is)."""
    t = np.asarray(t, dtype=float)
    if c.path:
        pt = np.array([0.0] + [p.t_s for p in c.path])
        px = np.array([c.position_m] + [p.position_m for p in c.path])
        # the last point at or before t (a point repeated in time: the later one)
        i = np.searchsorted(pt, t, side="right")
        nxt = np.minimum(i, pt.size - 1)
        t0, x0, t1, x1 = pt[i - 1], px[i - 1], pt[nxt], px[nxt]
        span = t1 - t0
        with np.errstate(invalid="ignore", divide="ignore"):
            x = np.where((i >= pt.size) | (span <= 0), np.where(i >= pt.size, px[-1], x1),
                         x0 + (x1 - x0) / span * (t - t0))
    else:
        x = np.full(t.shape, c.position_m)
    if c.motion_amplitude_m != 0.0:
        x = x + c.motion_amplitude_m * np.sin(2.0 * np.pi * c.motion_frequency_hz * t
                                              + c.motion_phase_rad)
    k = np.full(t.shape, c.stiffness_N_per_m)
    if c.stiffness_after_N_per_m is not None:
        t0, ramp, k0, k1 = c.stiffness_change_s, c.stiffness_ramp_s, c.stiffness_N_per_m, \
            c.stiffness_after_N_per_m
        frac = np.clip((t - t0) / ramp, 0.0, 1.0) if ramp > 0 else (t >= t0).astype(float)
        k = np.where(t < t0, k0, np.where(frac >= 1.0, k1, k0 + (k1 - k0) * frac))
    return x, k
