"""A point-mass quadrotor for the mock PX4 peer alone: rate response + point mass + drag + ground.

Frames: world NED (z down, ground at z = 0), body FRD, quaternion [w, x, y, z] FRD->NED.

Model (enough to exercise the offboard link honestly; the simulator flies rotorpy's rigid body):
* rates: a first-order response to the emulation's body-rate setpoint (time constant
  ``rate_tau_s``, about 20 ms like PX4's tuned rate loop);
* thrust: first-order motor lag ``motor_tau_s`` (SIH's T_TAU 0.05 s); force along -body z
  = thrust_01 / hover_thrust_01 * m * g (px4.md: no hover scaling in PX4 itself);
* translation: gravity + thrust + linear drag -k_d v; the ground stops the vehicle (landing
  faster than ``crash_speed_mps`` sets ``crashed``, reported, never hidden).
"""

from __future__ import annotations

import math

import numpy as np

from companion.frames import GRAVITY_MPS2, quat_mul, quat_normalize, quat_to_rot
from companion.sim.vehicle import VehicleState


class PointMassVehicle:
    """Implements :class:`companion.sim.vehicle.Vehicle`."""

    def __init__(self, mass_kg: float = 1.3, hover_thrust_01: float = 0.5,
                 position_ned_m=(0.0, 0.0, -2.0), yaw_rad: float = 0.0,
                 drag_per_s: float = 0.35, rate_tau_s: float = 0.02, motor_tau_s: float = 0.05,
                 crash_speed_mps: float = 3.0, t_s: float = 0.0):
        self.mass_kg = float(mass_kg)
        self.hover_thrust_01 = float(hover_thrust_01)
        self.drag_per_s = float(drag_per_s)
        self.rate_tau_s = float(rate_tau_s)
        self.motor_tau_s = float(motor_tau_s)
        self.crash_speed_mps = float(crash_speed_mps)
        p = np.asarray(position_ned_m, float)
        on_ground = p[2] >= 0.0
        q0 = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
        # in the air the motors start at hover (the pilot flew it there), on the ground at 0
        self._thrust = 0.0 if on_ground else self.hover_thrust_01
        self._s = VehicleState(
            t_s=float(t_s), position_ned_m=np.array([p[0], p[1], min(p[2], 0.0)]),
            velocity_ned_mps=np.zeros(3), q_frd_to_ned=q0, omega_frd_radps=np.zeros(3),
            specific_force_frd_mps2=np.array([0.0, 0.0, -GRAVITY_MPS2]), on_ground=bool(on_ground),
        )

    def state(self) -> VehicleState:
        return self._s

    def step(self, dt_s: float, rate_sp_frd_radps: np.ndarray, thrust_01: float) -> VehicleState:
        s = self._s
        dt = float(dt_s)
        q = s.q_frd_to_ned
        rate_sp = np.asarray(rate_sp_frd_radps, float)
        if not np.all(np.isfinite(rate_sp)):
            rate_sp = np.zeros(3)
        thrust_sp = float(thrust_01) if math.isfinite(thrust_01) else 0.0
        thrust_sp = min(max(thrust_sp, 0.0), 1.0)
        a = min(1.0, dt / self.rate_tau_s)
        omega = s.omega_frd_radps + a * (rate_sp - s.omega_frd_radps)
        # integrate the attitude: q_dot = 0.5 q * [0, omega]
        dq = 0.5 * quat_mul(q, np.array([0.0, *omega]))
        q = quat_normalize(q + dq * dt)

        self._thrust += min(1.0, dt / self.motor_tau_s) * (thrust_sp - self._thrust)
        R = quat_to_rot(q)
        f_body = np.array([0.0, 0.0, -self._thrust / self.hover_thrust_01 * self.mass_kg * GRAVITY_MPS2])
        g = np.array([0.0, 0.0, GRAVITY_MPS2])
        acc = R @ f_body / self.mass_kg + g - self.drag_per_s * s.velocity_ned_mps
        v = s.velocity_ned_mps + acc * dt
        p = s.position_ned_m + v * dt
        on_ground = False
        crashed = s.crashed
        if p[2] >= 0.0:  # the ground: stops the vehicle, levels it when pressed down
            if v[2] > self.crash_speed_mps:
                crashed = True
            p = np.array([p[0], p[1], 0.0])
            if acc[2] >= 0.0 or v[2] >= 0.0:
                v = np.zeros(3)
                acc = np.zeros(3)
                on_ground = True
                omega = np.zeros(3)
                yaw = math.atan2(R[1, 0], R[0, 0])
                q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
                R = quat_to_rot(q)
        specific_force = R.T @ (acc - g)
        self._s = VehicleState(
            t_s=s.t_s + dt, position_ned_m=p, velocity_ned_mps=v, q_frd_to_ned=q,
            omega_frd_radps=omega, specific_force_frd_mps2=specific_force,
            on_ground=on_ground, crashed=crashed,
        )
        return self._s


def make(options: dict) -> PointMassVehicle:
    """Factory of the mock's ``--vehicle point-mass`` (options: see :mod:`companion.sim.px4.cli`)."""
    keys = ("mass_kg", "hover_thrust_01", "position_ned_m", "yaw_rad", "drag_per_s", "t_s")
    return PointMassVehicle(**{k: options[k] for k in keys if k in options})
