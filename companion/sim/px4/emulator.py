"""The PX4 emulation: modes, offboard rules, failsafes, arming, the attitude loop and telemetry.

One library, two transports: the MAVLink mock peer (:mod:`companion.sim.px4.mavlink_peer`, a
process the real app talks to through MAVSDK over UDP, on the host's monotonic time) and direct
calls from the lockstep simulator (:mod:`companion.sim.px4.direct`, on simulated time).  Nothing
here reads a clock or touches a socket: every call carries its time ``t`` (seconds).

What it reproduces (../shared/design/px4.md):
* PX4's custom modes (``main << 16 | sub << 24``); OFFBOARD is DENIED unless attitude setpoints
  stream at > 2 Hz (no gap > 0.5 s) for > 1 s; a non-finite setpoint is dropped (PX4's receiver
  does the same) and does not count as signal;
* offboard loss: in OFFBOARD with no setpoint for ``COM_OF_LOSS_T`` s -> ``COM_OBL_RC_ACT``
  (position | altitude | hold | land);
* arming: always accepted; disarming in the air is DENIED unless forced (21196);
* in every mode but OFFBOARD a simple position controller holds (HOLD, POSCTL, ...), descends
  (LAND, then disarms on the ground) or flies back above the start point and lands (RTL);
* attitude: PX4's attitude controller (:mod:`companion.sim.px4.attitude`) with the table's gains,
  giving the vehicle a body-rate setpoint; thrust as sent (force = thrust / MPC_THR_HOVER * m g);
* telemetry (:meth:`Px4Emulator.measure`): attitude, body rates and specific force with the
  configured sensor noise (seeded).

Every mode change, command and setpoint goes to ``log`` (a callable taking a dict: the JSON-lines
records of the mock's ``--log``).  ``on_mode_change(old, new)`` lets a transport report it at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.frames import GRAVITY_MPS2, euler_zyx_from_quat, quat_from_euler_zyx, rot_to_quat
from companion.sim.px4.attitude import rate_setpoint_from_params
from companion.sim.px4.params import ParamTable
from companion.sim.vehicle import Vehicle, VehicleState

# PX4 custom modes: (main, sub)
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "READY": (4, 1), "TAKEOFF": (4, 2),
    "HOLD": (4, 3), "MISSION": (4, 4), "RTL": (4, 5), "LAND": (4, 6), "ACRO": (5, 0),
    "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}

# MAV_RESULT values (the emulation answers commands with these; the transport forwards them).
ACCEPTED, DENIED, UNSUPPORTED = 0, 2, 3
FORCE_DISARM_MAGIC = 21196


def mode_from_custom(custom_mode: int) -> str | None:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for name, (m, s) in MODES.items():
        if m == main and (s == sub or (m != 4 and s == 0)):
            return name
    return None


@dataclass(frozen=True)
class Telemetry:
    """What the autopilot's estimator reports at ``t_s`` (noise included)."""

    t_s: float
    q_frd_to_ned: np.ndarray
    omega_frd_radps: np.ndarray
    specific_force_frd_mps2: np.ndarray
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    on_ground: bool


@dataclass
class SensorNoise:
    gyro_radps: float = 0.0
    accel_mps2: float = 0.0
    attitude_rad: float = 0.0


class Px4Emulator:
    def __init__(self, vehicle: Vehicle, *, params: ParamTable | None = None, start_mode: str = "POSCTL",
                 start_armed: bool = True, noise: SensorNoise | None = None, seed: int = 0, log=None,
                 on_mode_change=None):
        self.vehicle = vehicle
        self.params = params or ParamTable({"MPC_THR_HOVER": getattr(vehicle, "hover_thrust_01", 0.5)})
        self.noise = noise or SensorNoise()
        self.rng = np.random.default_rng(seed)
        self.log = log or (lambda rec: None)
        self.on_mode_change = on_mode_change
        self.hooks: list = []  # hook(t, state, mode) after every physics step
        self.mode = start_mode
        self.armed = bool(start_armed)
        self.refuse_offboard = False  # a test's control: every OFFBOARD request is denied
        self.setpoints_received = 0
        self.last_sp_t: float | None = None
        self.stream_start_t: float | None = None
        self.last_sp_q = np.array([1.0, 0, 0, 0])
        self.last_sp_thrust = 0.0
        s = vehicle.state()
        self._hold_pos = s.position_ned_m.copy()
        self._hold_yaw = euler_zyx_from_quat(s.q_frd_to_ned)[2]
        self.home_ned_m = s.position_ned_m.copy()  # RTL flies back above it, then lands

    # ------------------------------------------------------------------ modes
    def set_mode(self, new: str, reason: str, t: float) -> None:
        if new == self.mode:
            return
        self.log({"kind": "mode", "t_s": t, "from": self.mode, "to": new, "reason": reason})
        old, self.mode = self.mode, new
        if new != "OFFBOARD":
            s = self.vehicle.state()
            self._hold_pos = s.position_ned_m.copy()
            self._hold_yaw = euler_zyx_from_quat(s.q_frd_to_ned)[2]
            if new == "RTL":  # back above home at the current height (PX4 climbs to RTL_RETURN_ALT first)
                self._hold_pos[:2] = self.home_ned_m[:2]
        if self.on_mode_change is not None:
            self.on_mode_change(old, new)

    def offboard_signal_ok(self, t: float) -> bool:
        return (self.last_sp_t is not None and self.stream_start_t is not None
                and t - self.last_sp_t < 0.5 and t - self.stream_start_t > 1.0)

    def request_mode(self, want: str | None, t: float, rec: dict | None = None) -> int:
        """A mode request (MAV_CMD_DO_SET_MODE / SET_MODE): -> MAV_RESULT."""
        if want is None:
            return UNSUPPORTED
        if want == "OFFBOARD" and (self.refuse_offboard or not self.offboard_signal_ok(t)):
            if rec is not None:
                rec["why"] = "refused by control channel" if self.refuse_offboard else "no setpoint stream > 2 Hz for > 1 s"
            return DENIED
        self.set_mode(want, "command", t)
        return ACCEPTED

    def request_arm(self, arm: bool, forced: bool = False) -> int:
        if arm:
            self.armed = True
            return ACCEPTED
        if self.vehicle.state().on_ground or forced:
            self.armed = False
            return ACCEPTED
        return DENIED  # PX4 refuses to disarm in the air unless forced

    # ------------------------------------------------------------------ setpoints
    def receive_setpoint(self, t: float, q_frd_to_ned, thrust_01: float, type_mask: int = 7) -> bool:
        """A SET_ATTITUDE_TARGET; False (dropped) when it is not finite."""
        q = [float(x) for x in q_frd_to_ned]
        thrust = float(thrust_01)
        if not (all(math.isfinite(x) for x in q) and math.isfinite(thrust)) or math.sqrt(sum(x * x for x in q)) < 1e-6:
            self.log({"kind": "setpoint_dropped", "t_s": t, "mode": self.mode})
            return False
        self.setpoints_received += 1
        if self.last_sp_t is None or t - self.last_sp_t >= 0.5:
            self.stream_start_t = t  # a new stream: PX4 needs > 1 s of it at > 2 Hz
        self.last_sp_t = t
        self.last_sp_q, self.last_sp_thrust = np.array(q), thrust
        self.log({"kind": "setpoint", "t_s": t, "q": q, "thrust": thrust, "type_mask": int(type_mask), "mode": self.mode})
        return True

    def check_offboard_loss(self, t: float) -> None:
        if self.mode == "OFFBOARD" and self.last_sp_t is not None and t - self.last_sp_t > self.params["COM_OF_LOSS_T"]:
            self.set_mode(self.params.loss_mode(), "failsafe", t)

    # ------------------------------------------------------------------ flight
    def _hold_setpoint(self, s: VehicleState) -> tuple[np.ndarray, float]:
        """The emulation's own position controller: HOLD / POSCTL / ... hold position, LAND descends."""
        kp, kd = 1.2, 1.8
        a = kp * (self._hold_pos - s.position_ned_m) - kd * s.velocity_ned_mps
        if self.mode == "LAND":
            a[2] = 1.5 * (0.7 - s.velocity_ned_mps[2])
        h = np.linalg.norm(a[:2])
        if h > 3.0:
            a[:2] *= 3.0 / h
        a[2] = float(np.clip(a[2], -4.0, 4.0))
        f = a - np.array([0.0, 0.0, GRAVITY_MPS2])  # specific force wanted (NED)
        z_b = -f / np.linalg.norm(f)
        x_c = np.array([math.cos(self._hold_yaw), math.sin(self._hold_yaw), 0.0])
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b)
        x_b = np.cross(y_b, z_b)
        thrust = float(np.linalg.norm(f)) / GRAVITY_MPS2 * self.params["MPC_THR_HOVER"]
        return rot_to_quat(np.column_stack([x_b, y_b, z_b])), min(thrust, 1.0)

    def physics(self, dt: float, t: float) -> VehicleState:
        """Advance the vehicle by ``dt`` to time ``t`` under the current mode, then the hooks."""
        s = self.vehicle.state()
        if not self.armed:
            q_sp, thrust = s.q_frd_to_ned, 0.0
        elif self.mode == "OFFBOARD":
            q_sp, thrust = self.last_sp_q, self.last_sp_thrust
        else:
            q_sp, thrust = self._hold_setpoint(s)
        q_sp = np.asarray(q_sp, float) / np.linalg.norm(q_sp)
        rate_sp = rate_setpoint_from_params(s.q_frd_to_ned, q_sp, self.params)
        s = self.vehicle.step(dt, rate_sp, thrust)
        if self.mode == "LAND" and s.on_ground and self.armed:
            self.armed = False
            self.set_mode("HOLD", "landed", t)
        if self.mode == "RTL" and np.linalg.norm(s.position_ned_m[:2] - self.home_ned_m[:2]) < 0.5 \
                and np.linalg.norm(s.velocity_ned_mps[:2]) < 0.5:
            self.set_mode("LAND", "rtl: home reached", t)
        for hook in self.hooks:
            hook(t, s, self.mode)
        return s

    # ------------------------------------------------------------------ telemetry
    def measure(self, t: float) -> Telemetry:
        """The estimator's output now: the vehicle's state with the sensor noise."""
        s = self.vehicle.state()
        n, r = self.noise, self.rng
        w = s.omega_frd_radps + (r.normal(0, n.gyro_radps, 3) if n.gyro_radps else 0.0)
        q = s.q_frd_to_ned
        if n.attitude_rad:
            roll, pitch, yaw = euler_zyx_from_quat(q)
            e = r.normal(0, n.attitude_rad, 3)
            q = quat_from_euler_zyx(roll + e[0], pitch + e[1], yaw + e[2])
        a = s.specific_force_frd_mps2 + (r.normal(0, n.accel_mps2, 3) if n.accel_mps2 else 0.0)
        return Telemetry(t, np.asarray(q, float), np.asarray(w, float), np.asarray(a, float),
                         s.position_ned_m.copy(), s.velocity_ned_mps.copy(), bool(s.on_ground))

    def state_dict(self) -> dict:
        s = self.vehicle.state()
        return {"mode": self.mode, "armed": self.armed, "refuse_offboard": self.refuse_offboard,
                "setpoints_received": self.setpoints_received, "last_setpoint_t_s": self.last_sp_t,
                "position_ned_m": s.position_ned_m.tolist(), "velocity_ned_mps": s.velocity_ned_mps.tolist(),
                "q_frd_to_ned": list(map(float, s.q_frd_to_ned)), "on_ground": s.on_ground, "crashed": s.crashed}
