"""Type stub for the compiled plant kernel (SI units throughout)."""
import numpy as np
from typing_extensions import disjoint_base

@disjoint_base
class Plant:
    ts: float  # control period [s]
    mass: float  # [kg]
    viscous: float  # viscous friction [N s/m]
    coulomb: float  # Coulomb friction [N]
    coulomb_velocity: float  # smoothing velocity of the Coulomb term [m/s]
    bias_force: float  # constant magnet bias [N]
    ripple_force: float  # amplitude of the bias ripple [N]
    ripple_period: float  # spatial period of the ripple [m]
    ripple_phase: float  # [rad]
    force_limit: float  # motor force saturation [N]
    encoder_resolution: float  # [m/count]; 0 = ideal
    force_noise_std: float  # [N], white per period
    contact_enabled: bool
    contact_position: float  # surface [m]
    contact_stiffness: float  # [N/m]
    contact_damping: float  # [N s/m]
    contact_side: int  # +1 or -1
    contact_velocity: float  # surface velocity [m/s] (a moving surface)
    contact_position0: float  # surface at t = 0 [m]
    contact_stiffness0: float  # stiffness before a change [N/m]
    motion_amplitude: float  # surface sine [m]
    motion_frequency: float  # [Hz]
    motion_phase: float  # [rad]
    stiffness_after: float  # [N/m]
    stiffness_change_t: float  # [s]
    stiffness_ramp: float  # [s]
    contact_profile: bool  # the contact changes in time
    stiffness_changes: bool
    periods: int  # periods advanced since reset
    substeps: int
    x: float  # true position [m]
    v: float  # true velocity [m/s]
    t: float  # plant time [s]
    applied_force: float  # motor force after saturation [N]
    contact_force: float  # force of the object on the motor [N]
    bias_now: float  # magnet bias force at the current position [N]
    friction_now: float  # friction force at the current velocity [N]
    saturated: bool
    def __init__(self, ts: float, mass: float, *, viscous: float = ..., coulomb: float = ...,
                 coulomb_velocity: float = ..., bias_force: float = ..., ripple_force: float = ...,
                 ripple_period: float = ..., ripple_phase: float = ..., force_limit: float = ...,
                 encoder_resolution: float = ..., force_noise_std: float = ..., substeps: int = ...,
                 contact_enabled: bool = ..., contact_position: float = ...,
                 contact_stiffness: float = ..., contact_damping: float = ..., contact_side: int = ...,
                 x0: float = ..., v0: float = ..., seed: int = ...,
                 contact_path: object = ..., motion_amplitude: float = ...,
                 motion_frequency: float = ..., motion_phase: float = ...,
                 stiffness_after: float | None = ..., stiffness_change_t: float = ...,
                 stiffness_ramp: float = ...) -> None: ...
    def reset(self) -> None: ...
    def step(self, force_cmd: float) -> None: ...
    def step_many(self, forces: np.ndarray) -> None:
        """One period per force [N] (float64, contiguous), as step() each."""
    @property
    def encoder_counts(self) -> int: ...
    def measured_position(self) -> float: ...
