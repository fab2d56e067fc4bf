"""The simulated vehicle seen by the mock PX4 peer: its state and the protocol of its physics.

All in PX4 frames: world NED, body FRD, quaternion [w, x, y, z] FRD->NED.  A vehicle integrates
its own dynamics given PX4-style attitude setpoints (the mock's emulated attitude loop lives in
the vehicle implementation, since it depends on what the physics accepts).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class VehicleState:
    t_s: float
    position_ned_m: np.ndarray  # (3,)
    velocity_ned_mps: np.ndarray  # (3,)
    q_frd_to_ned: np.ndarray  # (4,) w, x, y, z
    omega_frd_radps: np.ndarray  # (3,) body rates
    specific_force_frd_mps2: np.ndarray  # (3,) what an IMU measures: about (0, 0, -9.81) at hover
    on_ground: bool = False
    crashed: bool = False  # hit the ground (or an obstacle) too fast: reported, never hidden


class Vehicle(Protocol):
    mass_kg: float
    hover_thrust_01: float

    def state(self) -> VehicleState: ...

    def step(self, dt_s: float, q_sp_frd_to_ned: np.ndarray, thrust_01: float) -> VehicleState:
        """Advance ``dt_s`` seconds tracking the attitude setpoint with normalised thrust 0..1
        (force = thrust_01 / hover_thrust_01 * m * g along -body z)."""
        ...
