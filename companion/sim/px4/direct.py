"""The PX4 emulation by direct calls: the lockstep simulator's autopilot link, on simulated time.

:class:`DirectLink` has the face of :class:`companion.io.autopilot.AutopilotLink` that the app's
tick uses (newest telemetry, flight mode and when it changed, armed, stale-telemetry check,
enable / disable / send, the watchdog's emergency stop) and synchronous versions of its requests
(``start_offboard``, ``stop_offboard``, ``arm`` -> :class:`~companion.io.autopilot.CommandResult`).
Telemetry arrives when the driver :meth:`publishes <DirectLink.publish>` a sample of the
emulation (at ``link.telemetry_rate_hz``, as the real link asks PX4 for); a setpoint reaches the
emulation at the instant the app sends it.  Sample times are the simulated clock's.
"""

from __future__ import annotations

import math
import threading

import numpy as np

from companion.io.autopilot import CommandResult, Latest
from companion.messages import ImuSample
from companion.sim.px4.emulator import ACCEPTED, Px4Emulator, Telemetry

_RESULT_NAMES = {0: "SUCCESS", 1: "TEMPORARILY_REJECTED", 2: "COMMAND_DENIED", 3: "UNSUPPORTED", 4: "FAILED"}


class DirectLink:
    url = "lockstep://px4-emulation"

    def __init__(self, px4: Px4Emulator, cfg, clock):
        self.px4, self.cfg, self.clock = px4, cfg, clock
        self.attitude_q = Latest(clock)  # newest Telemetry (attitude and rates come together)
        self.rates = Latest(clock)
        self.imu_raw = Latest(clock)
        self.flight_mode_h = Latest(clock)
        self.armed_h = Latest(clock)
        self._lock = threading.Lock()
        self._commanding = False
        self._closed = False
        self.sent = 0
        self.last_sent_t_s = -math.inf
        self.send_errors = 0

    # ------------------------------------------------------------------ telemetry
    def publish(self, tel: Telemetry) -> None:
        """A telemetry sample arrives (its time is the clock's now)."""
        for h in (self.attitude_q, self.rates, self.imu_raw):
            h.set(tel)

    async def connect(self) -> None:  # the interface of AutopilotLink; nothing to wait for
        return None

    def read_param_float(self, name: str) -> tuple[float | None, str]:
        """The emulation's parameter (what the MAVLink peer serves to MAVSDK's param plugin)."""
        v = self.px4.params.get(name)
        return (None, "DOES_NOT_EXIST") if v is None else (float(v), "")

    @property
    def connected(self) -> bool:
        return not self._closed

    @property
    def flight_mode(self) -> str:
        mode = self.px4.mode
        if mode != self.flight_mode_h.value:
            self.flight_mode_h.set(mode)
        return mode

    @property
    def armed(self) -> bool:
        return bool(self.px4.armed)

    def telemetry_problem(self, now: float) -> str | None:
        stale = self.cfg.telemetry_stale_s
        if self.attitude_q.value is None:
            return "no attitude / angular-velocity telemetry yet"
        age = self.attitude_q.age_s(now)
        if age > stale:
            return f"attitude telemetry stale ({age * 1e3:.0f} ms > {stale * 1e3:.0f} ms)"
        return None

    def imu(self) -> ImuSample | None:
        tel = self.attitude_q.value
        if tel is None:
            return None
        return ImuSample(t_s=self.attitude_q.t_s, gyro_frd_radps=tel.omega_frd_radps, q_frd_to_ned=tel.q_frd_to_ned,
                         accel_frd_mps2=tel.specific_force_frd_mps2, z_ned_m=float(tel.position_ned_m[2]),
                         vz_ned_mps=float(tel.velocity_ned_mps[2]), vx_ned_mps=float(tel.velocity_ned_mps[0]),
                         vy_ned_mps=float(tel.velocity_ned_mps[1]))

    # ------------------------------------------------------------------ commanding
    def enable_commanding(self) -> None:
        with self._lock:
            self.last_sent_t_s = self.clock.now()
            self._commanding = not self._closed

    def disable_commanding(self) -> None:
        with self._lock:
            self._commanding = False

    @property
    def commanding(self) -> bool:
        return self._commanding

    def send_attitude(self, cmd) -> bool:
        q = np.asarray(cmd.q_frd_to_ned, float)
        thrust = float(cmd.thrust_01)
        if not (np.all(np.isfinite(q)) and math.isfinite(thrust)):
            return False
        with self._lock:
            if not self._commanding:
                return False
            now = self.clock.now()
            self.px4.receive_setpoint(now, q, thrust)
            self.sent += 1
            self.last_sent_t_s = now
        return True

    # ------------------------------------------------------------------ requests (synchronous)
    @staticmethod
    def _result(code: int) -> CommandResult:
        return CommandResult(code == ACCEPTED, _RESULT_NAMES.get(code, str(code)))

    def start_offboard(self) -> CommandResult:
        if self._closed:
            return CommandResult(False, "link closed")
        return self._result(self.px4.request_mode("OFFBOARD", self.clock.now()))

    def stop_offboard(self, timeout_s: float | None = None, then: str = "HOLD") -> CommandResult:
        """Stop commanding, then PX4 HOLD (offboard stop), LAND or RTL."""
        self.disable_commanding()
        if self._closed:
            return CommandResult(False, "link closed")
        return self._result(self.px4.request_mode(then, self.clock.now()))

    def emergency_stop(self) -> CommandResult:
        return self.stop_offboard()

    def arm(self) -> CommandResult:
        if self._closed:
            return CommandResult(False, "link closed")
        return self._result(self.px4.request_arm(True))

    def close(self) -> None:
        with self._lock:
            self._commanding = False
            self._closed = True
