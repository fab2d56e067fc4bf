"""A 1.3 kg quadrotor on rotorpy's rigid body, motors and drag, under the PX4 emulation's attitude
loop (:mod:`companion.sim.px4.attitude` gives the body-rate setpoint).

Promises (PX4 frames: world NED, body FRD, q [w, x, y, z] FRD->NED; rotorpy works in ENU/FLU with
[x, y, z, w] quaternions and is converted at this edge only):

* thrust: force = thrust_01 / hover_thrust_01 * m * g along -body z (px4.md), so the profile's hover
  thrust holds altitude exactly;
* rate loop: a first-order response of ``rate_tau_s`` to the body-rate setpoint (PX4's PID rate
  loop is about 20 ms),
  realised through rotorpy's ``cmd_ctbr`` (body-rate P gain 1 / tau) on top of its motor lag;
* ground: the plane z_ned = 0.  Touching it faster than ``crash_speed_mps`` or tilted more than
  ``crash_tilt_deg`` is a crash: ``crashed`` turns True, the motors stop and stay stopped (a
  crash is reported, never hidden).  An external check (walls, the target) may call
  :meth:`RotorpyVehicle.crash`.

:meth:`state` is the truth; :meth:`measured` adds the profile's sensor noise (what telemetry sends).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from companion.frames import (
    M_ENU_NED,
    M_FLU_FRD,
    quat_mul,
    quat_normalize,
    quat_to_rot,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_wxyz,
    rot_to_quat,
)
from companion.sim.vehicle import VehicleState

def scaled_hummingbird_params(mass_kg: float = 1.3) -> dict:
    """rotorpy's hummingbird, mass and inertia scaled to ``mass_kg`` (same geometry and rotors:
    thrust / weight 3.9 at 1.3 kg)."""
    from rotorpy.vehicles.hummingbird_params import quad_params

    p = copy.deepcopy(quad_params)
    s = mass_kg / p["mass"]
    p["mass"] = mass_kg
    for k in ("Ixx", "Iyy", "Izz", "Ixy", "Iyz", "Ixz"):
        p[k] = p[k] * s
    return p


class RotorpyVehicle:
    """Implements :class:`companion.sim.vehicle.Vehicle`."""

    def __init__(self, *, mass_kg: float = 1.3, hover_thrust_01: float = 0.5,
                 position_ned_m=(0.0, 0.0, -1.7), yaw_rad: float = 0.0, rate_tau_s: float = 0.02,
                 gyro_noise_radps: float = 0.0, accel_noise_mps2: float = 0.0, attitude_noise_rad: float = 0.0,
                 crash_speed_mps: float = 1.0, crash_tilt_deg: float = 60.0, seed: int = 0,
                 integrator: str = "rk2"):
        from rotorpy.vehicles.multirotor import Multirotor

        self.mass_kg = float(mass_kg)
        self.hover_thrust_01 = float(hover_thrust_01)
        self.rate_tau_s = float(rate_tau_s)
        self.crash_speed_mps = float(crash_speed_mps)
        self.crash_tilt_rad = math.radians(crash_tilt_deg)
        self.noise = (float(gyro_noise_radps), float(accel_noise_mps2), float(attitude_noise_rad))
        self._rng = np.random.default_rng(seed)
        params = scaled_hummingbird_params(mass_kg)
        params["k_w"] = 1.0 / self.rate_tau_s
        self._params = params
        g = 9.81  # rotorpy's gravity: use the same value so that hover is exact
        self._g = g
        w_hover = math.sqrt(self.mass_kg * g / (params["num_rotors"] * params["k_eta"]))
        q_ned = np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)])
        self._rp_state = {
            "x": M_ENU_NED @ np.asarray(position_ned_m, float),
            "v": np.zeros(3),
            "q": self._q_flu_enu_xyzw(q_ned),
            "w": np.zeros(3),
            "wind": np.zeros(3),
            "rotor_speeds": np.full(4, w_hover),
        }
        self._integrator = integrator
        self._mr = Multirotor(params, initial_state=self._rp_state, control_abstraction="cmd_ctbr",
                              aero=True, enable_ground=False,
                              integrator_kwargs={"method": integrator if integrator not in ("rk4", "rk2") else "RK23"})
        self._t = 0.0
        self._specific_force_frd = np.array([0.0, 0.0, -g])
        self._on_ground = False
        self.crashed = False
        self.crash_reason = ""
        self._state: VehicleState | None = None
        self.last_rate_sp_frd = np.zeros(3)
        self.last_thrust_n = self.mass_kg * g

    # ------------------------------------------------------------------ frame edges
    @staticmethod
    def _q_flu_enu_xyzw(q_frd_ned: np.ndarray) -> np.ndarray:
        R = M_ENU_NED @ quat_to_rot(q_frd_ned) @ M_FLU_FRD
        return quat_xyzw_from_wxyz(rot_to_quat(R))

    @staticmethod
    def _q_frd_ned(q_flu_enu_xyzw: np.ndarray) -> np.ndarray:
        R = M_ENU_NED @ quat_to_rot(quat_wxyz_from_xyzw(q_flu_enu_xyzw)) @ M_FLU_FRD
        return rot_to_quat(R)

    def _integrate(self, s: dict, control: dict, dt_s: float) -> dict:
        """One step of rotorpy's dynamics: its own ``Multirotor.step`` (scipy solve_ivp: "RK23",
        "RK45"), or a fixed RK4 / RK2 step on the same ``_s_dot_fn`` with the same clipped rotor
        commands (cheaper: solve_ivp's set-up dominates at dt = 5 ms)."""
        mr = self._mr
        if self._integrator not in ("rk4", "rk2"):
            return mr.step(s, control, dt_s)
        from rotorpy.vehicles.multirotor import Multirotor

        cmd = np.clip(mr.get_cmd_motor_speeds(s, control), mr.rotor_speed_min, mr.rotor_speed_max)
        x = Multirotor._pack_state(s)
        f = mr._s_dot_fn
        k1 = f(0.0, x, cmd)
        if self._integrator == "rk2":  # midpoint: stable for the 5 ms motor lag at dt <= 10 ms
            x1 = x + dt_s * f(0.0, x + 0.5 * dt_s * k1, cmd)
        else:
            k2 = f(0.0, x + 0.5 * dt_s * k1, cmd)
            k3 = f(0.0, x + 0.5 * dt_s * k2, cmd)
            k4 = f(0.0, x + dt_s * k3, cmd)
            x1 = x + dt_s / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out = Multirotor._unpack_state(x1)
        out["q"] = out["q"] / np.linalg.norm(out["q"])
        out["rotor_speeds"] = np.clip(out["rotor_speeds"], mr.rotor_speed_min, mr.rotor_speed_max)
        return out

    # ------------------------------------------------------------------ protocol
    def state(self) -> VehicleState:
        """The truth now (cached until the next step or crash: treat it as read-only)."""
        if self._state is not None:
            return self._state
        s = self._rp_state
        self._state = VehicleState(
            t_s=self._t,
            position_ned_m=M_ENU_NED @ s["x"],
            velocity_ned_mps=M_ENU_NED @ s["v"],
            q_frd_to_ned=self._q_frd_ned(s["q"]),
            omega_frd_radps=M_FLU_FRD @ s["w"],
            specific_force_frd_mps2=self._specific_force_frd.copy(),
            on_ground=bool(self._on_ground),  # plain bools: the mock puts them in JSON
            crashed=bool(self.crashed),
        )
        return self._state

    def measured(self) -> VehicleState:
        """The state as the autopilot's sensors report it: gyro, accel and attitude noise added."""
        st = dataclasses.replace(self.state())
        gn, an, qn = self.noise
        r = self._rng
        if gn:
            st.omega_frd_radps = st.omega_frd_radps + r.normal(0.0, gn, 3)
        if an:
            st.specific_force_frd_mps2 = st.specific_force_frd_mps2 + r.normal(0.0, an, 3)
        if qn:
            dq = np.array([1.0, *(0.5 * r.normal(0.0, qn, 3))])
            st.q_frd_to_ned = quat_normalize(quat_mul(st.q_frd_to_ned, dq))
        return st

    def crash(self, reason: str) -> None:
        """Declare a crash (ground, wall, target): the motors stop for good."""
        if not self.crashed:
            self.crashed = True
            self.crash_reason = reason
            self._state = None

    def step(self, dt_s: float, rate_sp_frd_radps: np.ndarray, thrust_01: float) -> VehicleState:
        dt_s = float(dt_s)
        if dt_s <= 0:
            return self.state()
        self._state = None
        s = self._rp_state
        v_before = s["v"].copy()
        if self.crashed:
            # Wreck: no thrust; it falls (no drag) and then rests on the ground.
            x, v = s["x"].copy(), np.zeros(3)
            vz = float(s["v"][2]) - self._g * dt_s if x[2] > 0.0 else 0.0
            x[2] = max(0.0, x[2] + vz * dt_s)
            v[2] = vz if x[2] > 0.0 else 0.0
            s = dict(s, x=x, v=v, w=np.zeros(3), rotor_speeds=np.zeros(4))
            self._rp_state = s
            self._t += dt_s
            R = quat_to_rot(self._q_frd_ned(s["q"]))
            self._specific_force_frd = np.zeros(3) if x[2] > 0.0 else R.T @ np.array([0.0, 0.0, -self._g])
            self._on_ground = bool(x[2] <= 0.0)
            return self.state()
        rate_sp = np.asarray(rate_sp_frd_radps, float)
        thrust = min(max(float(thrust_01), 0.0), 1.0) if math.isfinite(thrust_01) else math.nan
        if not np.all(np.isfinite(rate_sp)) or not math.isfinite(thrust):
            rate_sp, thrust = np.zeros(3), 0.0
        self.last_rate_sp_frd = rate_sp
        self.last_thrust_n = thrust / self.hover_thrust_01 * self.mass_kg * self._g
        control = {"cmd_thrust": self.last_thrust_n, "cmd_w": M_FLU_FRD @ rate_sp}
        s = self._integrate(s, control, dt_s)
        self._t += dt_s
        # Ground plane z_enu = 0.
        if s["x"][2] <= 0.0:
            vz = float(s["v"][2])
            tilt = math.acos(max(-1.0, min(1.0, quat_to_rot(quat_wxyz_from_xyzw(s["q"]))[2, 2])))
            if -vz > self.crash_speed_mps or tilt > self.crash_tilt_rad:
                self.crash(f"hit the ground at {-vz:.1f} m/s, tilt {math.degrees(tilt):.0f} deg")
            s["x"][2] = 0.0
            s["v"] = np.where(np.arange(3) == 2, max(0.0, s["v"][2]), 0.3 * s["v"])
            self._on_ground = True
        else:
            self._on_ground = False
        self._rp_state = s
        a_enu = (s["v"] - v_before) / dt_s
        f_enu = a_enu + np.array([0.0, 0.0, self._g])  # specific force = a - g
        R_flu_enu = quat_to_rot(quat_wxyz_from_xyzw(s["q"]))
        self._specific_force_frd = M_FLU_FRD @ (R_flu_enu.T @ f_enu)
        return self.state()


_OPTION_KEYS = {"mass_kg", "hover_thrust_01", "position_ned_m", "yaw_rad", "rate_tau_s", "gyro_noise_radps",
                "accel_noise_mps2", "attitude_noise_rad", "crash_speed_mps", "crash_tilt_deg", "seed", "integrator"}


def make(options: dict | None = None, **kwargs) -> RotorpyVehicle:
    """Factory of the mock's ``--vehicle rotorpy``: ``options`` is the
    mock's dict (mass_kg, hover_thrust_01, position_ned_m, yaw_rad, physics_dt_s, profile, ...);
    keys it does not know are ignored, keyword arguments override.  Sensor noise stays off here:
    the mock adds the profile's noise to what it sends (``measured()`` is for direct use)."""
    opts = dict(options or {})
    opts.update(kwargs)
    profile = opts.get("profile")
    cfg: dict = {}
    if profile is not None:
        cfg.update(mass_kg=profile.controller.mass_kg, hover_thrust_01=profile.sim.hover_thrust_01)
    cfg.update({k: v for k, v in opts.items() if k in _OPTION_KEYS})
    return RotorpyVehicle(**cfg)
