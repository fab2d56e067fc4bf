"""A mock PX4 autopilot: a pymavlink peer with PX4's identity, modes and offboard semantics.

Run it as its own process::

    python -m companion.sim.mock_px4 --mavlink udpout:127.0.0.1:14540 --log sp.jsonl

What it reproduces (../shared/design/px4.md, mavsdk.md):
* HEARTBEAT 1 Hz (plus one at once on every mode change) as MAV_TYPE_QUADROTOR /
  MAV_AUTOPILOT_PX4, base mode CUSTOM_MODE_ENABLED (+ SAFETY_ARMED), PX4 custom modes
  (``main << 16 | sub << 24``);
* ATTITUDE 100 Hz, ATTITUDE_QUATERNION 50 Hz, HIGHRES_IMU 50 Hz (body FRD, zacc about -9.81 at
  rest), LOCAL_POSITION_NED 30 Hz, EXTENDED_SYS_STATE 5 Hz; MAV_CMD_SET_MESSAGE_INTERVAL (511,
  what MAVSDK's ``set_rate_*`` sends) is honoured up to ``1 / physics_dt``;
* COMMAND_LONG / COMMAND_INT: 400 arm/disarm, 176 set mode, 511; 512 answers the messages it
  streams, every other command gets MAV_RESULT_UNSUPPORTED; every command is ACKed;
* OFFBOARD is DENIED unless SET_ATTITUDE_TARGET streams at > 2 Hz (no gap > 0.5 s) for > 1 s;
* offboard loss: in OFFBOARD with no setpoint for ``--offboard-loss-timeout`` s (COM_OF_LOSS_T)
  it switches to ``--offboard-loss-action`` (position | altitude | hold | land);
* in every mode but OFFBOARD its own simple position controller holds (HOLD, POSCTL, ...) or
  descends (LAND, then disarms on the ground).

Log (``--log FILE``, JSON lines, ``t_s`` = ``time.monotonic()``, shared by processes on a host):
``{"kind": "setpoint", "t_s", "q": [w,x,y,z], "thrust", "type_mask", "mode"}``,
``{"kind": "mode", "t_s", "from", "to", "reason"}`` (reason: command | pilot | failsafe | landed),
``{"kind": "command", "t_s", "command", "params", "result", "mode_requested"?}``,
``{"kind": "control", "t_s", "request"}`` and ``{"kind": "start"|"stop", "t_s"}``.

Control channel: JSON over UDP on 127.0.0.1 (``--control-port``, 0 = a free port).  Once ready
the mock prints ONE line on stdout: ``{"ready": true, "control_port": N, "pid": P}``.
Requests (each answered with a JSON object, ``{"ok": true, ...}`` or ``{"ok": false, "error"}``):
``{"cmd": "state"}`` (mode, armed, position, setpoint counts, ...),
``{"cmd": "heartbeat", "on": false}`` (stop heartbeats only: MAVSDK reports a disconnect 3 s later),
``{"cmd": "link", "on": false}`` (drop everything both ways: a dead radio),
``{"cmd": "pilot_mode", "mode": "POSCTL"}`` (the pilot flips the mode switch),
``{"cmd": "refuse_offboard", "on": true}``, ``{"cmd": "offboard_loss", "timeout_s", "action"}``,
``{"cmd": "quit"}``.

Plug-ins (so the simulator adds physics and a camera WITHOUT editing this file):
``--vehicle simple`` (default, :mod:`companion.sim.simple_vehicle`) or ``--vehicle
module:factory`` where ``factory(options: dict) -> Vehicle`` (options: mass_kg, hover_thrust_01,
position_ned_m, yaw_rad, physics_dt_s, profile, plus every ``--vehicle-opt K=V``);
``--extension module:function`` (repeatable) where ``function(mock: MockPx4, options: dict)`` may
call ``mock.add_hook`` and may return a hook; hooks are ``hook(t_s, state: VehicleState, mode)``
called after every physics step (keep them fast; render in your own thread).  Options come from
``--ext-opt K=V`` (values parsed as JSON when they parse).  In Python: ``MockPx4(vehicle, hooks,
options)`` then ``run()``.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from companion.frames import GRAVITY_MPS2, euler_zyx_from_quat, quat_from_euler_zyx, rot_to_quat  # noqa: E402
from companion.sim.vehicle import Vehicle, VehicleState  # noqa: E402

mavlink = mavutil.mavlink

# PX4 custom modes: (main, sub)
MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "READY": (4, 1), "TAKEOFF": (4, 2),
    "HOLD": (4, 3), "MISSION": (4, 4), "RTL": (4, 5), "LAND": (4, 6), "ACRO": (5, 0),
    "OFFBOARD": (6, 0), "STABILIZED": (7, 0),
}
FAILSAFE_MODES = {"position": "POSCTL", "altitude": "ALTCTL", "hold": "HOLD", "land": "LAND"}
MSG_IDS = {
    "HEARTBEAT": mavlink.MAVLINK_MSG_ID_HEARTBEAT, "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "EXTENDED_SYS_STATE": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
}
DEFAULT_RATES_HZ = {"HEARTBEAT": 1.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "HIGHRES_IMU": 50.0,
                    "LOCAL_POSITION_NED": 30.0, "EXTENDED_SYS_STATE": 5.0}


def mode_from_custom(custom_mode: int) -> str | None:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    for name, (m, s) in MODES.items():
        if m == main and (s == sub or (m != 4 and s == 0)):
            return name
    return None


@dataclass
class MockOptions:
    mavlink_url: str = "udpout:127.0.0.1:14540"
    control_port: int = 0
    log_path: str | None = None
    offboard_loss_timeout_s: float = 1.0
    offboard_loss_action: str = "hold"
    physics_dt_s: float = 0.005
    rates_hz: dict = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    start_mode: str = "POSCTL"
    start_armed: bool = True
    gyro_noise_radps: float = 0.0
    accel_noise_mps2: float = 0.0
    attitude_noise_rad: float = 0.0
    seed: int = 0


class MockPx4:
    """The peer.  ``run()`` blocks in the calling thread until ``stop()`` or a ``quit`` request."""

    def __init__(self, vehicle: Vehicle, hooks=(), options: MockOptions | None = None):
        self.vehicle = vehicle
        self.hooks = list(hooks)
        self.opt = options or MockOptions()
        self.rng = np.random.default_rng(self.opt.seed)
        self.mode = self.opt.start_mode
        self.armed = bool(self.opt.start_armed)
        self.heartbeat_on = True
        self.link_on = True
        self.refuse_offboard = False
        self.loss_timeout_s = float(self.opt.offboard_loss_timeout_s)
        self.loss_action = self.opt.offboard_loss_action
        self.setpoints_received = 0
        self.dropped_while_link_off = 0
        self.last_sp_t: float | None = None
        self.stream_start_t: float | None = None
        self.last_sp_q = np.array([1.0, 0, 0, 0])
        self.last_sp_thrust = 0.0
        self._hold_pos = vehicle.state().position_ned_m.copy()
        self._hold_yaw = euler_zyx_from_quat(vehicle.state().q_frd_to_ned)[2]
        self._running = threading.Event()
        self._t0 = time.monotonic()
        self._intervals = {MSG_IDS[k]: 1.0 / v for k, v in self.opt.rates_hz.items() if v > 0}
        self._default_intervals = dict(self._intervals)
        self._log = open(self.opt.log_path, "a", buffering=1, encoding="utf-8") if self.opt.log_path else None
        self.conn = mavutil.mavlink_connection(self.opt.mavlink_url, source_system=1, source_component=1,
                                               dialect="common", autoreconnect=True)
        self.ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ctl.bind(("127.0.0.1", self.opt.control_port))
        self.control_port = self.ctl.getsockname()[1]
        self.ctl.setblocking(False)

    # ------------------------------------------------------------------ plumbing
    def add_hook(self, hook) -> None:
        self.hooks.append(hook)

    def log(self, rec: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def stop(self) -> None:
        self._running.clear()

    def set_mode(self, new: str, reason: str) -> None:
        if new == self.mode:
            return
        t = time.monotonic()
        self.log({"kind": "mode", "t_s": t, "from": self.mode, "to": new, "reason": reason})
        old, self.mode = self.mode, new
        if new != "OFFBOARD":
            s = self.vehicle.state()
            self._hold_pos = s.position_ned_m.copy()
            self._hold_yaw = euler_zyx_from_quat(s.q_frd_to_ned)[2]
        if old != new and self.heartbeat_on and self.link_on:
            self._send_heartbeat()  # report the change at once (PX4 also streams it; we are eager)

    def _boot_ms(self, t: float) -> int:
        return int(t * 1000.0) & 0xFFFFFFFF  # monotonic since boot, like PX4's hrt

    # ------------------------------------------------------------------ outgoing
    def _send_heartbeat(self) -> None:
        main, sub = MODES[self.mode]
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                     (main << 16) | (sub << 24), status)

    def _send(self, msgid: int, t: float) -> None:
        s = self.vehicle.state()
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if self.heartbeat_on:
                self._send_heartbeat()
            return
        w = s.omega_frd_radps + (self.rng.normal(0, self.opt.gyro_noise_radps, 3) if self.opt.gyro_noise_radps else 0.0)
        q = s.q_frd_to_ned
        if self.opt.attitude_noise_rad:
            r, p, y = euler_zyx_from_quat(q)
            n = self.rng.normal(0, self.opt.attitude_noise_rad, 3)
            q = quat_from_euler_zyx(r + n[0], p + n[1], y + n[2])
        if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            r, p, y = euler_zyx_from_quat(q)
            self.conn.mav.attitude_send(self._boot_ms(t), r, p, y, *map(float, w))
        elif msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.conn.mav.attitude_quaternion_send(self._boot_ms(t), *map(float, q), *map(float, w))
        elif msgid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            a = s.specific_force_frd_mps2 + (self.rng.normal(0, self.opt.accel_noise_mps2, 3) if self.opt.accel_noise_mps2 else 0.0)
            alt = -float(s.position_ned_m[2])
            self.conn.mav.highres_imu_send(int(t * 1e6), *map(float, a), *map(float, w), 0.2, 0.0, 0.4,
                                           1013.25, 0.0, alt, 25.0, 0x1FFF)
        elif msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self.conn.mav.local_position_ned_send(self._boot_ms(t), *map(float, s.position_ned_m), *map(float, s.velocity_ned_mps))
        elif msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND if s.on_ground else mavlink.MAV_LANDED_STATE_IN_AIR
            self.conn.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    # ------------------------------------------------------------------ incoming
    def _offboard_signal_ok(self, t: float) -> bool:
        return (self.last_sp_t is not None and self.stream_start_t is not None
                and t - self.last_sp_t < 0.5 and t - self.stream_start_t > 1.0)

    def _ack(self, msg, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _handle_command(self, msg, t: float) -> None:
        cmd = int(msg.command)
        params = [float(getattr(msg, f"param{i}", 0.0) or 0.0) for i in range(1, 8)] if msg.get_type() == "COMMAND_LONG" \
            else [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        rec = {"kind": "command", "t_s": t, "command": cmd, "params": [float(p) for p in params]}
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = params[0] > 0.5
            forced = abs(params[1] - 21196) < 0.5
            if arm:
                self.armed, result = True, mavlink.MAV_RESULT_ACCEPTED
            elif self.vehicle.state().on_ground or forced:
                self.armed, result = False, mavlink.MAV_RESULT_ACCEPTED
            else:
                result = mavlink.MAV_RESULT_DENIED  # PX4 refuses to disarm in the air unless forced
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            custom = (int(params[1]) << 16) | (int(params[2]) << 24)
            want = mode_from_custom(custom)
            rec["mode_requested"] = want
            if want is None:
                result = mavlink.MAV_RESULT_UNSUPPORTED
            elif want == "OFFBOARD" and (self.refuse_offboard or not self._offboard_signal_ok(t)):
                result = mavlink.MAV_RESULT_DENIED
                rec["why"] = "refused by control channel" if self.refuse_offboard else "no setpoint stream > 2 Hz for > 1 s"
            else:
                self.set_mode(want, "command")
                result = mavlink.MAV_RESULT_ACCEPTED
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(params[0]), params[1]
            if mid in self._default_intervals or mid in MSG_IDS.values():
                if interval_us < 0:
                    self._intervals.pop(mid, None)
                elif interval_us == 0:
                    if mid in self._default_intervals:
                        self._intervals[mid] = self._default_intervals[mid]
                else:
                    self._intervals[mid] = max(interval_us * 1e-6, self.opt.physics_dt_s)
                result = mavlink.MAV_RESULT_ACCEPTED
        elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            mid = int(params[0])
            if mid in MSG_IDS.values():
                self._send(mid, t)
                result = mavlink.MAV_RESULT_ACCEPTED
        rec["result"] = int(result)
        self.log(rec)
        self._ack(msg, cmd, result)

    def _handle_mavlink(self, t: float) -> None:
        while True:
            try:
                msg = self.conn.recv_match(blocking=False)
            except (OSError, ConnectionError):
                return
            if msg is None:
                return
            if not self.link_on:
                self.dropped_while_link_off += 1
                continue
            typ = msg.get_type()
            if typ == "SET_ATTITUDE_TARGET":
                q = [float(x) for x in msg.q]
                thrust = float(msg.thrust)
                self.setpoints_received += 1
                if self.last_sp_t is None or t - self.last_sp_t >= 0.5:
                    self.stream_start_t = t  # a new stream: PX4 needs > 1 s of it at > 2 Hz
                self.last_sp_t = t
                self.last_sp_q, self.last_sp_thrust = np.array(q), thrust
                self.log({"kind": "setpoint", "t_s": t, "q": q, "thrust": thrust, "type_mask": int(msg.type_mask),
                          "mode": self.mode})
            elif typ in ("COMMAND_LONG", "COMMAND_INT"):
                self._handle_command(msg, t)
            elif typ == "SET_MODE":
                want = mode_from_custom(int(msg.custom_mode))
                if want and not (want == "OFFBOARD" and (self.refuse_offboard or not self._offboard_signal_ok(t))):
                    self.set_mode(want, "command")

    def _handle_control(self, t: float) -> None:
        while True:
            try:
                data, addr = self.ctl.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            try:
                req = json.loads(data.decode("utf-8"))
                reply = self._control(req, t)
            except Exception as e:  # a bad request must never kill the autopilot
                reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            self.ctl.sendto(json.dumps(reply).encode(), addr)

    def _control(self, req: dict, t: float) -> dict:
        cmd = req.get("cmd")
        if cmd != "state":
            self.log({"kind": "control", "t_s": t, "request": req})
        if cmd == "state":
            s = self.vehicle.state()
            return {"ok": True, "t_s": t, "mode": self.mode, "armed": self.armed, "heartbeat": self.heartbeat_on,
                    "link": self.link_on, "refuse_offboard": self.refuse_offboard,
                    "setpoints_received": self.setpoints_received, "last_setpoint_t_s": self.last_sp_t,
                    "dropped_while_link_off": self.dropped_while_link_off,
                    "position_ned_m": s.position_ned_m.tolist(), "velocity_ned_mps": s.velocity_ned_mps.tolist(),
                    "q_frd_to_ned": list(map(float, s.q_frd_to_ned)), "on_ground": s.on_ground, "crashed": s.crashed,
                    "intervals_s": {str(k): v for k, v in self._intervals.items()}}
        if cmd == "heartbeat":
            self.heartbeat_on = bool(req.get("on", True))
        elif cmd == "link":
            self.link_on = bool(req.get("on", True))
        elif cmd == "pilot_mode":
            mode = str(req.get("mode", "POSCTL")).upper()
            if mode not in MODES:
                return {"ok": False, "error": f"unknown mode {mode!r}; known: {sorted(MODES)}"}
            self.set_mode(mode, "pilot")
        elif cmd == "refuse_offboard":
            self.refuse_offboard = bool(req.get("on", True))
        elif cmd == "offboard_loss":
            self.loss_timeout_s = float(req.get("timeout_s", self.loss_timeout_s))
            action = req.get("action", self.loss_action)
            if action not in FAILSAFE_MODES:
                return {"ok": False, "error": f"action must be one of {sorted(FAILSAFE_MODES)}"}
            self.loss_action = action
        elif cmd == "quit":
            self.stop()
        else:
            return {"ok": False, "error": f"unknown cmd {cmd!r}"}
        return {"ok": True}

    # ------------------------------------------------------------------ flight
    def _hold_setpoint(self, s: VehicleState) -> tuple[np.ndarray, float]:
        """The mock's own position controller: HOLD / POSCTL / ... hold position, LAND descends."""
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
        thrust = float(np.linalg.norm(f)) / GRAVITY_MPS2 * self.vehicle.hover_thrust_01
        return rot_to_quat(np.column_stack([x_b, y_b, z_b])), min(thrust, 1.0)

    def _physics(self, dt: float, t: float) -> None:
        s = self.vehicle.state()
        if not self.armed:
            q_sp, thrust = s.q_frd_to_ned, 0.0
        elif self.mode == "OFFBOARD":
            q_sp, thrust = self.last_sp_q, self.last_sp_thrust
        else:
            q_sp, thrust = self._hold_setpoint(s)
        s = self.vehicle.step(dt, q_sp, thrust)
        if self.mode == "LAND" and s.on_ground and self.armed:
            self.armed = False
            self.set_mode("HOLD", "landed")
        for hook in self.hooks:
            hook(t, s, self.mode)

    def run(self) -> None:
        self._running.set()
        self.log({"kind": "start", "t_s": time.monotonic(), "mode": self.mode, "armed": self.armed})
        dt = self.opt.physics_dt_s
        now = time.monotonic()
        t_phys = now
        due = {mid: now for mid in self._intervals}
        fds = [self.conn.port.fileno(), self.ctl.fileno()]
        try:
            while self._running.is_set():
                now = time.monotonic()
                nxt = min([t_phys + dt] + [due.get(m, now + 1.0) for m in self._intervals])
                try:
                    readable, _, _ = select.select(fds, [], [], max(0.0, nxt - now))
                except InterruptedError:
                    readable = []
                now = time.monotonic()
                if fds[0] in readable:
                    self._handle_mavlink(now)
                if fds[1] in readable:
                    self._handle_control(now)
                if now - t_phys > 0.25:  # far behind (the host stalled): do not fast-forward seconds
                    t_phys = now - dt
                while t_phys + dt <= now:
                    t_phys += dt
                    self._physics(dt, t_phys)
                if (self.mode == "OFFBOARD" and self.last_sp_t is not None
                        and now - self.last_sp_t > self.loss_timeout_s):
                    self.set_mode(FAILSAFE_MODES[self.loss_action], "failsafe")
                if self.link_on:
                    for mid, interval in list(self._intervals.items()):
                        if due.setdefault(mid, now) <= now:
                            self._send(mid, now)
                            due[mid] = due[mid] + interval if now - due[mid] < interval else now + interval
        finally:
            self.log({"kind": "stop", "t_s": time.monotonic()})
            if self._log is not None:
                self._log.close()
                self._log = None
            self.conn.close()
            self.ctl.close()


# ---------------------------------------------------------------------------- command line
def build_parser():
    """The flags documented above (in :mod:`companion.sim.mock_px4_cli`)."""
    from companion.sim.mock_px4_cli import build_parser as bp

    return bp()


def main(argv: list[str] | None = None) -> int:
    from companion.sim.mock_px4_cli import main as m

    return m(argv)


if __name__ == "__main__":
    sys.exit(main())
