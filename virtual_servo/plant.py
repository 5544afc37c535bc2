"""Build the plant kernel from configuration."""
from __future__ import annotations

from virtual_servo._plant import Plant


def plant_from_config(plant_cfg, sample_time_s: float, seed: int = 0) -> Plant:
    """A :class:`Plant` for a :class:`hil.config.PlantConfig` at control period ``sample_time_s`` [s]."""
    c = plant_cfg
    return Plant(
        sample_time_s, c.mass_kg, viscous=c.viscous_Ns_per_m, coulomb=c.coulomb_N,
        bias_force=c.bias_force_N, ripple_force=c.bias_ripple_N,
        ripple_period=c.bias_ripple_period_m, force_limit=c.force_limit_N,
        encoder_resolution=c.encoder_resolution_m, force_noise_std=c.force_noise_N,
        substeps=c.substeps, contact_enabled=c.contact.enabled,
        contact_position=c.contact.position_m, contact_stiffness=c.contact.stiffness_N_per_m,
        contact_damping=c.contact.damping_Ns_per_m, contact_side=c.contact.side,
        x0=c.initial_position_m, seed=seed,
        contact_path=[(p.t_s, p.position_m) for p in c.contact.path],
        motion_amplitude=c.contact.motion_amplitude_m,
        motion_frequency=c.contact.motion_frequency_hz, motion_phase=c.contact.motion_phase_rad,
        stiffness_after=c.contact.stiffness_after_N_per_m,
        stiffness_change_t=c.contact.stiffness_change_s, stiffness_ramp=c.contact.stiffness_ramp_s,
    )


__all__ = ["Plant", "plant_from_config"]
