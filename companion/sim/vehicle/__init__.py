"""The simulated vehicle under the PX4 emulation: its state and the protocol of its physics.

All in PX4 frames: world NED, body FRD, quaternion [w, x, y, z] FRD->NED.  A vehicle integrates
its own dynamics given what PX4's attitude controller outputs: a body-rate setpoint and the
normalised collective thrust (the attitude loop itself is the emulation's,
:mod:`companion.sim.px4.attitude`); its rate response stands for PX4's rate loop.

* :mod:`.rotorpy_body`: rotorpy's rigid body, rotors and drag at 1.3 kg (the simulator's vehicle);
* :mod:`.point_mass`: a point mass with the same first-order rate response (the mock PX4's
  default when it runs alone, without rotorpy: link and protocol tests).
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

    def step(self, dt_s: float, rate_sp_frd_radps: np.ndarray, thrust_01: float) -> VehicleState:
        """Advance ``dt_s`` seconds tracking the body-rate setpoint with normalised thrust 0..1
        (force = thrust_01 / hover_thrust_01 * m * g along -body z)."""
        ...
