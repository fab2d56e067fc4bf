"""The PX4 emulation over MAVLink: a pymavlink peer with PX4's identity, for the real-time path.

Run it as its own process (``python -m companion.sim.px4 --mavlink udpout:127.0.0.1:14540 --log
sp.jsonl``; flags in :mod:`companion.sim.px4.cli`).  The behaviour (modes, offboard rules,
failsafes, attitude loop, parameters) is :class:`~companion.sim.px4.emulator.Px4Emulator`'s; this
module is the transport, on the host's ``time.monotonic()``:

* HEARTBEAT 1 Hz (plus one at once on every mode change) as MAV_TYPE_QUADROTOR /
  MAV_AUTOPILOT_PX4, base mode CUSTOM_MODE_ENABLED (+ SAFETY_ARMED), PX4 custom modes;
* ATTITUDE 100 Hz, ATTITUDE_QUATERNION 50 Hz, HIGHRES_IMU 50 Hz (body FRD, zacc about -9.81 at
  rest), LOCAL_POSITION_NED 30 Hz, EXTENDED_SYS_STATE 5 Hz; MAV_CMD_SET_MESSAGE_INTERVAL (511,
  what MAVSDK's ``set_rate_*`` sends) is honoured up to ``1 / physics_dt``;
* COMMAND_LONG / COMMAND_INT: 400 arm/disarm, 176 set mode, 21 land, 20 return to launch, 511; 512 answers the messages it
  streams, every other command gets MAV_RESULT_UNSUPPORTED; every command is ACKed;
  SET_ATTITUDE_TARGET and SET_MODE go to the emulation;
* the parameter protocol as PX4 serves it (MAVSDK's param plugin speaks the non-extended one):
  PARAM_REQUEST_READ by name (index -1) or index, PARAM_REQUEST_LIST (every parameter, in
  :class:`~companion.sim.px4.params.ParamTable` order), PARAM_SET (clamped, echoed) -> PARAM_VALUE
  with ``param_count`` / ``param_index``; REAL32 values as floats, INT32 ones byte-wise in the float
  field (PX4's MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); an unknown name gets no answer.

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
``{"cmd": "param", "name": "MPC_THR_HOVER", "value": 0.6}`` (PX4's parameter, as if set on the
ground station; the emulation reads it at once), ``{"cmd": "params", "on": false}`` (stop answering
the parameter protocol), ``{"cmd": "quit"}``.

Plug-ins (so the simulator adds physics and a camera WITHOUT editing this file): the vehicle
(any :class:`~companion.sim.vehicle.Vehicle`) and hooks ``hook(t_s, state: VehicleState, mode)``
called after every physics step (keep them fast; render in your own thread or process).
In Python: ``MockPx4(vehicle, hooks, options)`` then ``run()``.
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from companion.frames import euler_zyx_from_quat  # noqa: E402
from companion.sim.px4.emulator import MODES, UNSUPPORTED, Px4Emulator, SensorNoise, mode_from_custom  # noqa: E402
from companion.sim.px4.params import OFFBOARD_LOSS_ACTIONS, SPECS, ParamTable  # noqa: E402
from companion.sim.vehicle import Vehicle  # noqa: E402

mavlink = mavutil.mavlink

FAILSAFE_MODES = {"position": "POSCTL", "altitude": "ALTCTL", "hold": "HOLD", "land": "LAND"}  # COM_OBL_RC_ACT
MSG_IDS = {
    "HEARTBEAT": mavlink.MAVLINK_MSG_ID_HEARTBEAT, "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "EXTENDED_SYS_STATE": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
}
PARAM_TYPES = {"REAL32": mavlink.MAV_PARAM_TYPE_REAL32, "INT32": mavlink.MAV_PARAM_TYPE_INT32}
DEFAULT_RATES_HZ = {"HEARTBEAT": 1.0, "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "HIGHRES_IMU": 50.0,
                    "LOCAL_POSITION_NED": 30.0, "EXTENDED_SYS_STATE": 5.0}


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
        self.opt = opt = options or MockOptions()
        self._log = open(opt.log_path, "a", buffering=1, encoding="utf-8") if opt.log_path else None
        params = ParamTable({"COM_OF_LOSS_T": opt.offboard_loss_timeout_s,
                             "COM_OBL_RC_ACT": OFFBOARD_LOSS_ACTIONS[opt.offboard_loss_action],
                             "MPC_THR_HOVER": getattr(vehicle, "hover_thrust_01", 0.5)})
        self.px4 = Px4Emulator(vehicle, params=params, start_mode=opt.start_mode, start_armed=opt.start_armed,
                               noise=SensorNoise(opt.gyro_noise_radps, opt.accel_noise_mps2, opt.attitude_noise_rad),
                               seed=opt.seed, log=self.log, on_mode_change=self._on_mode_change)
        self.px4.hooks.extend(hooks)
        self.heartbeat_on = True
        self.link_on = True
        self.params_on = True
        self.dropped_while_link_off = 0
        self._running = threading.Event()
        self._intervals = {MSG_IDS[k]: 1.0 / v for k, v in opt.rates_hz.items() if v > 0}
        self._default_intervals = dict(self._intervals)
        self.conn = mavutil.mavlink_connection(opt.mavlink_url, source_system=1, source_component=1,
                                               dialect="common", autoreconnect=True)
        self.ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.ctl.bind(("127.0.0.1", opt.control_port))
        self.control_port = self.ctl.getsockname()[1]
        self.ctl.setblocking(False)

    # ------------------------------------------------------------------ plumbing
    @property
    def vehicle(self) -> Vehicle:
        return self.px4.vehicle

    @property
    def mode(self) -> str:
        return self.px4.mode

    def add_hook(self, hook) -> None:
        self.px4.hooks.append(hook)

    def log(self, rec: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def stop(self) -> None:
        self._running.clear()

    def _on_mode_change(self, old: str, new: str) -> None:
        if self.heartbeat_on and self.link_on:
            self._send_heartbeat()  # report the change at once (PX4 also streams it; we are eager)

    @staticmethod
    def _boot_ms(t: float) -> int:
        return int(t * 1000.0) & 0xFFFFFFFF  # monotonic since boot, like PX4's hrt

    # ------------------------------------------------------------------ outgoing
    def _send_heartbeat(self) -> None:
        main, sub = MODES[self.px4.mode]
        armed = self.px4.armed
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                     (main << 16) | (sub << 24), status)

    def _send(self, msgid: int, t: float) -> None:
        if msgid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if self.heartbeat_on:
                self._send_heartbeat()
            return
        m = self.px4.measure(t)
        w, q = m.omega_frd_radps, m.q_frd_to_ned
        if msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            r, p, y = euler_zyx_from_quat(q)
            self.conn.mav.attitude_send(self._boot_ms(t), r, p, y, *map(float, w))
        elif msgid == mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            self.conn.mav.attitude_quaternion_send(self._boot_ms(t), *map(float, q), *map(float, w))
        elif msgid == mavlink.MAVLINK_MSG_ID_HIGHRES_IMU:
            a = m.specific_force_frd_mps2
            alt = -float(m.position_ned_m[2])
            self.conn.mav.highres_imu_send(int(t * 1e6), *map(float, a), *map(float, w), 0.2, 0.0, 0.4,
                                           1013.25, 0.0, alt, 25.0, 0x1FFF)
        elif msgid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self.conn.mav.local_position_ned_send(self._boot_ms(t), *map(float, m.position_ned_m),
                                                  *map(float, m.velocity_ned_mps))
        elif msgid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND if m.on_ground else mavlink.MAV_LANDED_STATE_IN_AIR
            self.conn.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    # ------------------------------------------------------------------ incoming
    def _ack(self, msg, command: int, result: int) -> None:
        self.conn.mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _handle_command(self, msg, t: float) -> None:
        cmd = int(msg.command)
        params = [float(getattr(msg, f"param{i}", 0.0) or 0.0) for i in range(1, 8)] if msg.get_type() == "COMMAND_LONG" \
            else [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        rec = {"kind": "command", "t_s": t, "command": cmd, "params": [float(p) for p in params]}
        result = UNSUPPORTED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self.px4.request_arm(params[0] > 0.5, forced=abs(params[1] - 21196) < 0.5)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            want = mode_from_custom((int(params[1]) << 16) | (int(params[2]) << 24))
            rec["mode_requested"] = want
            result = self.px4.request_mode(want, t, rec)
        elif cmd in (mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH):  # MAVSDK's action land / RTL
            want = "LAND" if cmd == mavlink.MAV_CMD_NAV_LAND else "RTL"
            rec["mode_requested"] = want
            result = self.px4.request_mode(want, t, rec)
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
                self.px4.receive_setpoint(t, msg.q, msg.thrust, int(msg.type_mask))
            elif typ in ("COMMAND_LONG", "COMMAND_INT"):
                self._handle_command(msg, t)
            elif typ == "SET_MODE":
                self.px4.request_mode(mode_from_custom(int(msg.custom_mode)), t)
            elif typ in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET") and self._for_us(msg):
                self._handle_param(msg, typ, t)

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _for_us(msg) -> bool:
        return int(msg.target_system) in (0, 1) and int(msg.target_component) in (0, 1)

    def _handle_param(self, msg, typ: str, t: float) -> None:
        table = self.px4.params
        rec = {"kind": "param", "t_s": t, "request": typ}
        names = table.names()
        if typ == "PARAM_REQUEST_LIST":
            todo = names
        else:
            pid = msg.param_id
            name = (pid.decode("ascii", "replace") if isinstance(pid, bytes) else str(pid)).rstrip("\0")
            if typ == "PARAM_REQUEST_READ" and int(msg.param_index) >= 0:
                idx = int(msg.param_index)
                name = names[idx] if idx < len(names) else ""
            rec["name"] = name
            todo = [name] if name in names else []
            if todo and typ == "PARAM_SET" and self.params_on:
                kind = PARAM_TYPES[SPECS[name].type]
                wire = float(msg.param_value)
                rec["value"] = table.set(name, self._decode(wire, kind) if int(msg.param_type) == kind else wire)
        rec["answered"] = bool(todo) and self.params_on
        self.log(rec)
        if rec["answered"]:
            for name in todo:
                self._send_param(name, names.index(name), len(names))

    def _send_param(self, name: str, index: int, count: int) -> None:
        kind = PARAM_TYPES[SPECS[name].type]
        v = self.px4.params[name]
        wire = struct.unpack("<f", struct.pack("<i", int(v)))[0] if kind == mavlink.MAV_PARAM_TYPE_INT32 else float(v)
        self.conn.mav.param_value_send(name.encode("ascii"), wire, kind, count, index)

    @staticmethod
    def _decode(wire: float, kind: int) -> float:
        if kind == mavlink.MAV_PARAM_TYPE_INT32:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        return wire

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
        px4 = self.px4
        if cmd != "state":
            self.log({"kind": "control", "t_s": t, "request": req})
        if cmd == "state":
            return {"ok": True, "t_s": t, **px4.state_dict(), "heartbeat": self.heartbeat_on, "link": self.link_on,
                    "dropped_while_link_off": self.dropped_while_link_off,
                    "intervals_s": {str(k): v for k, v in self._intervals.items()}}
        if cmd == "heartbeat":
            self.heartbeat_on = bool(req.get("on", True))
        elif cmd == "link":
            self.link_on = bool(req.get("on", True))
        elif cmd == "pilot_mode":
            mode = str(req.get("mode", "POSCTL")).upper()
            if mode not in MODES:
                return {"ok": False, "error": f"unknown mode {mode!r}; known: {sorted(MODES)}"}
            px4.set_mode(mode, "pilot", t)
        elif cmd == "refuse_offboard":
            px4.refuse_offboard = bool(req.get("on", True))
        elif cmd == "offboard_loss":
            action = req.get("action")
            if action is not None and action not in OFFBOARD_LOSS_ACTIONS:
                return {"ok": False, "error": f"action must be one of {sorted(OFFBOARD_LOSS_ACTIONS)}"}
            if "timeout_s" in req:
                px4.params.set("COM_OF_LOSS_T", float(req["timeout_s"]))
            if action is not None:
                px4.params.set("COM_OBL_RC_ACT", OFFBOARD_LOSS_ACTIONS[action])
        elif cmd == "param":
            name = str(req.get("name", ""))
            if name not in px4.params.names():
                return {"ok": False, "error": f"unknown parameter {name!r}; known: {px4.params.names()}"}
            return {"ok": True, "value": px4.params.set(name, float(req["value"]))}
        elif cmd == "params":
            self.params_on = bool(req.get("on", True))
        elif cmd == "quit":
            self.stop()
        else:
            return {"ok": False, "error": f"unknown cmd {cmd!r}"}
        return {"ok": True}

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        self._running.set()
        self.log({"kind": "start", "t_s": time.monotonic(), "mode": self.px4.mode, "armed": self.px4.armed})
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
                    self.px4.physics(dt, t_phys)
                self.px4.check_offboard_loss(now)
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
