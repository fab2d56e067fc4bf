"""The MAVLink link to PX4 through MAVSDK >= 4 (the native binding: ctypes over libcmavsdk).

Promises
--------
* :meth:`AutopilotLink.connect` adds the profile's connection URL (udpin://, udpout://,
  serial://...), waits ``link.autopilot_timeout_s`` for an autopilot and raises
  :class:`LinkError` with a message an operator can act on; then raises the attitude,
  angular-velocity and IMU rates to ``link.telemetry_rate_hz``.
* Telemetry is kept as the NEWEST sample only: MAVSDK's callbacks (on its own thread) overwrite
  small holders; no queue exists that could grow.  We subscribe on the synchronous plugins under
  the asyncio wrappers (``TelemetryAsync._plugin``) on purpose: the asyncio generators hand every
  sample to the loop through an unbounded queue and wake the loop each time (600 wake-ups/s at
  200 Hz x 3 streams), which is both a backlog risk and jitter.  Sample times ``t_s`` are the
  app's clock (:mod:`companion.clock`, monotonic) at arrival.
* :meth:`send_attitude` converts our ``q_frd_to_ned`` to the ZYX roll / pitch / yaw degrees that
  ``Attitude(roll_deg, pitch_deg, yaw_deg, thrust_value)`` takes and queues it with the
  synchronous plugin call (about 150 us, no thread-pool hop at 100 Hz).  It is thread-safe and
  refuses to send while commanding is disabled: :meth:`emergency_stop` (callable from any thread,
  used by the app's watchdog thread) disables it FIRST, then asks PX4 for HOLD, so MAVSDK's own
  20 Hz re-send of the last setpoint can never keep flying a stale command.
* Offboard start / stop and arm use MAVSDK's ``*_async`` callbacks (never a blocked executor
  thread, so shutdown cannot hang on a lost link) with ``link.command_timeout_s``.
* No call of ours blocks a thread inside MAVSDK where a ``*_async`` form exists (rates, offboard,
  arm, the watchdog's HOLD).  The one blocking call (a parameter read: the param plugin has no
  async form) runs in a thread of its own and is counted in flight.
* :meth:`close` destroys the plugins (their subscriptions first), then the Mavsdk instance, which
  stops MAVSDK's own threads (idempotent).  Destroying MAVSDK under a call still in flight in
  another thread would free what that call uses: ``close`` waits for it (bounded) and otherwise
  leaves the instance to the process exit (``leaked``; ``companion run`` exits right after).
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from companion.clock import MONOTONIC
from companion.config import LinkConfig
from companion.frames import euler_zyx_from_quat
from companion.messages import AttitudeThrust, ImuSample

log = logging.getLogger("companion.autopilot")
_mavsdk_log = logging.getLogger("companion.mavsdk")
_log_routed = False
# The ctypes trampolines of one-shot ``*_async`` calls, kept past every destroy: a plugin's destroy
# frees its own, but an answer (or MAVSDK's timeout) to a command still in flight arrives later and
# would jump into freed memory (a SIGSEGV seen on a stop right after "requesting OFFBOARD").  A few
# small objects per flight.
_RETIRED_CALLBACKS: list = []


class LinkError(Exception):
    """The autopilot link cannot be used (bad URL, no autopilot, ...): a clear, final message."""


class Latest:
    """Newest-sample holder written by MAVSDK's thread, read by the loop (attribute writes are atomic)."""

    __slots__ = ("value", "t_s", "count", "clock")

    def __init__(self, clock=MONOTONIC):
        self.value = None
        self.t_s = -math.inf
        self.count = 0
        self.clock = clock

    def set(self, value, _ud=None) -> None:
        self.t_s = self.clock.now()
        self.value = value
        self.count += 1

    def age_s(self, now: float) -> float:
        return now - self.t_s


@dataclass
class CommandResult:
    ok: bool
    reason: str = ""


def _route_mavsdk_logs() -> None:
    """MAVSDK's C++ log lines go to Python logging (debug for info, as is) instead of stderr."""
    global _log_routed
    if _log_routed:
        return
    from mavsdk.logging import LogLevel, log_subscribe

    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.DEBUG, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level, message, file, line):
        _mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True

    log_subscribe(handler)
    _log_routed = True


def attitude_angles_deg(q_frd_to_ned: np.ndarray) -> tuple[float, float, float]:
    """ZYX roll, pitch, yaw in degrees of an FRD->NED quaternion: what MAVSDK's Attitude takes."""
    r, p, y = euler_zyx_from_quat(q_frd_to_ned)
    return math.degrees(r), math.degrees(p), math.degrees(y)


class AutopilotLink:
    """One PX4 through MAVSDK.  Create, ``await connect()``, use, ``close()``."""

    def __init__(self, cfg: LinkConfig, connect_url: str | None = None, clock=None):
        self.cfg = cfg
        self.url = connect_url or cfg.connect_url
        self.clock = clock = clock or MONOTONIC
        self._mavsdk = None
        self._system = None
        self._tel = self._off = self._act = self._param = None  # every plugin wrapper stays referenced
        self.attitude_q = Latest(clock)  # mavsdk Quaternion
        self.rates = Latest(clock)  # AngularVelocityBody
        self.imu_raw = Latest(clock)  # Imu (HIGHRES_IMU)
        self.pos_vel = Latest(clock)  # PositionVelocityNed (LOCAL_POSITION_NED)
        self.distance = Latest(clock)  # DistanceSensor (DISTANCE_SENSOR), when PX4 has one
        self.flight_mode_h = Latest(clock)  # FlightMode (polled; t_s = when it last changed)
        self.armed_h = Latest(clock)  # bool (polled)
        self.connected_h = Latest(clock)  # bool (polled)
        self._cmd_lock = threading.Lock()
        self._commanding = False
        self._closed = False
        self._busy = threading.Condition()  # blocking MAVSDK calls in flight in other threads
        self._in_flight = 0
        self.leaked = False  # close() left the Mavsdk instance to the process exit
        self._waiters: set[threading.Event] = set()
        self.sent = 0
        self.last_sent_t_s = -math.inf
        self.send_errors = 0

    # ------------------------------------------------------------------ connection
    async def connect(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        _route_mavsdk_logs()
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as e:
            raise LinkError(f"cannot open the autopilot connection {self.url!r}: {e} "
                            "(expected udpin://HOST:PORT, udpout://HOST:PORT or serial:///dev/X:BAUD)") from None
        system = await self._mavsdk.first_autopilot(timeout_s=self.cfg.autopilot_timeout_s)
        if system is None:
            raise LinkError(f"no autopilot heartbeat on {self.url} within {self.cfg.autopilot_timeout_s:g} s: "
                            "is PX4 running, and is its MAVLink instance sending to this address/port?")
        self._system = system
        self._tel, self._off, self._act = TelemetryAsync(system), OffboardAsync(system), ActionAsync(system)
        tp = self._tel._plugin
        self._subs = [
            tp.subscribe_attitude_quaternion(self.attitude_q.set),
            tp.subscribe_attitude_angular_velocity_body(self.rates.set),
            tp.subscribe_imu(self.imu_raw.set),
            tp.subscribe_position_velocity_ned(self.pos_vel.set),  # the altitude guard's height and climb rate
            tp.subscribe_distance_sensor(self.distance.set),
        ]
        # Flight mode, armed and connection state are POLLED (MAVSDK's cached values): their
        # callbacks fire on change only, and MAVSDK drops callbacks when Python lags ("a
        # subscriber is not keeping up", seen here under load) -- a lost mode change would
        # hide a pilot taking over.
        try:
            log.info("autopilot found on %s: %s", self.url, await system.autopilot_type())
        except Exception:  # informational only
            pass
        await self.set_rates(self.cfg.telemetry_rate_hz)

    async def read_param_float(self, name: str, timeout_s: float = 4.0) -> tuple[float | None, str]:
        """PX4's float parameter ``name`` through MAVSDK's param plugin -> (value, "") or (None, why).

        The plugin has only a blocking read (MAVSDK answers within its own 6 x 0.5 s retries): it
        runs in a thread of its own, counted in flight so that :meth:`close` never destroys MAVSDK
        under it; the loop only awaits its answer (``timeout_s``)."""
        from mavsdk.asyncio.plugins.param import ParamAsync

        if self._system is None or self._closed:
            return None, "link closed"
        if self._param is None:
            self._param = ParamAsync(self._system)
        plugin = self._param._plugin
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        def read() -> None:
            try:
                out = (float(plugin.get_param_float(name)), "")
            except Exception as e:  # ParamError (TIMEOUT, DOES_NOT_EXIST, ...), RuntimeError after destroy
                out = (None, str(getattr(getattr(e, "result", None), "name", "") or e))
            finally:
                with self._busy:
                    self._in_flight -= 1
                    self._busy.notify_all()
            try:
                loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(out))
            except RuntimeError:  # the loop is gone
                pass

        with self._busy:
            self._in_flight += 1
        threading.Thread(target=read, name="companion-param", daemon=True).start()
        try:
            return await asyncio.wait_for(asyncio.shield(fut), timeout_s)
        except asyncio.TimeoutError:
            return None, f"no answer within {timeout_s:g} s"

    async def set_rates(self, rate_hz: float) -> None:
        # The *_async forms: the asyncio wrappers would block executor threads inside MAVSDK for up
        # to its 2 s timeout, which a stop during connect could neither cancel nor safely outlive.
        from mavsdk.plugins.telemetry import TelemetryResult

        tp = self._tel._plugin
        calls = [tp.set_rate_attitude_quaternion_async, tp.set_rate_attitude_euler_async, tp.set_rate_imu_async]
        res = await asyncio.gather(*(self._await_result(lambda cb, c=c: c(rate_hz, cb), TelemetryResult.SUCCESS,
                                                        self.cfg.command_timeout_s) for c in calls))
        for c, r in zip(calls, res):
            if not r.ok:
                log.warning("telemetry %s(%g Hz) failed: %s", c.__name__, rate_hz, r.reason)

    # ------------------------------------------------------------------ telemetry
    def _poll(self, holder: Latest, getter, default):
        if self._closed or getter is None:
            return default if holder.value is None else holder.value
        try:
            v = getter()
        except Exception:  # destroyed meanwhile
            return default if holder.value is None else holder.value
        if v != holder.value:
            holder.set(v)
        return v

    @property
    def connected(self) -> bool:
        s = self._system
        return bool(self._poll(self.connected_h, s._system.is_connected if s is not None else None, False)) \
            and not self._closed

    @property
    def flight_mode(self) -> str:
        tp = self._tel._plugin if self._tel is not None else None
        v = self._poll(self.flight_mode_h, tp.flight_mode if tp is not None else None, None)
        return "UNKNOWN" if v is None else getattr(v, "name", str(v))

    @property
    def armed(self) -> bool:
        tp = self._tel._plugin if self._tel is not None else None
        return bool(self._poll(self.armed_h, tp.armed if tp is not None else None, False))

    def telemetry_problem(self, now: float) -> str | None:
        """None when attitude and rates are fresh and finite, else why not."""
        stale = self.cfg.telemetry_stale_s
        if self.attitude_q.value is None or self.rates.value is None:
            return "no attitude / angular-velocity telemetry yet"
        a_age, r_age = self.attitude_q.age_s(now), self.rates.age_s(now)
        if a_age > stale:
            return f"attitude telemetry stale ({a_age * 1e3:.0f} ms > {stale * 1e3:.0f} ms)"
        if r_age > stale:
            return f"angular-velocity telemetry stale ({r_age * 1e3:.0f} ms > {stale * 1e3:.0f} ms)"
        return None

    def imu(self) -> ImuSample | None:
        """The newest attitude + body rates (+ specific force), or None before the first sample."""
        q, w = self.attitude_q.value, self.rates.value
        if q is None or w is None:
            return None
        gyro = np.array([w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s], float)
        t = max(self.attitude_q.t_s, self.rates.t_s)
        accel = None
        raw = self.imu_raw.value
        if raw is not None and self.imu_raw.age_s(self.clock.now()) <= self.cfg.telemetry_stale_s:
            a = raw.acceleration_frd
            accel = np.array([a.forward_m_s2, a.right_m_s2, a.down_m_s2], float)
            if self.imu_raw.t_s > t:  # the fresher gyro wins
                g = raw.angular_velocity_frd
                gyro = np.array([g.forward_rad_s, g.right_rad_s, g.down_rad_s], float)
                t = self.imu_raw.t_s
        z = vz = vx = vy = dist = None
        now = self.clock.now()
        pv = self.pos_vel.value
        if pv is not None and self.pos_vel.age_s(now) <= self.cfg.telemetry_stale_s:
            z, vz = float(pv.position.down_m), float(pv.velocity.down_m_s)
            vx, vy = float(pv.velocity.north_m_s), float(pv.velocity.east_m_s)
        ds = self.distance.value
        if ds is not None and self.distance.age_s(now) <= self.cfg.telemetry_stale_s:
            d = float(ds.current_distance_m)
            if math.isfinite(d) and float(ds.minimum_distance_m) <= d <= float(ds.maximum_distance_m):
                dist = d
        return ImuSample(t_s=t, gyro_frd_radps=gyro, q_frd_to_ned=np.array([q.w, q.x, q.y, q.z], float),
                         accel_frd_mps2=accel, z_ned_m=z, vz_ned_mps=vz, distance_bottom_m=dist,
                         vx_ned_mps=vx, vy_ned_mps=vy)

    def imu_autopilot_t_s(self) -> float | None:
        """The autopilot's timestamp (s since its boot) of the newest HIGHRES_IMU, for latency checks."""
        raw = self.imu_raw.value
        return None if raw is None else raw.timestamp_us * 1e-6

    # ------------------------------------------------------------------ commanding
    def enable_commanding(self) -> None:
        """Allow sends; the freshness clock starts now (the first send follows in the same tick)."""
        with self._cmd_lock:
            self.last_sent_t_s = self.clock.now()
            self._commanding = not self._closed

    def disable_commanding(self) -> None:
        with self._cmd_lock:
            self._commanding = False

    @property
    def commanding(self) -> bool:
        return self._commanding

    def send_attitude(self, cmd: AttitudeThrust) -> bool:
        """Queue one (already sanitised) setpoint.  False when commanding is disabled or it failed."""
        from mavsdk.plugins.offboard import Attitude

        roll, pitch, yaw = attitude_angles_deg(cmd.q_frd_to_ned)
        thrust = float(cmd.thrust_01)
        if not (math.isfinite(roll) and math.isfinite(pitch) and math.isfinite(yaw) and math.isfinite(thrust)):
            return False  # never reaches MAVSDK, which does not validate (mavsdk.md)
        with self._cmd_lock:
            if not self._commanding or self._off is None:
                return False
            try:
                self._off._plugin.set_attitude(Attitude(roll, pitch, yaw, thrust))
            except Exception as e:  # OffboardError / RuntimeError after destroy
                self.send_errors += 1
                log.warning("set_attitude failed: %s", e)
                return False
            self.sent += 1
            self.last_sent_t_s = self.clock.now()
        return True

    async def _await_result(self, start_async, ok_value, timeout_s: float):
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        def done(result, _ud=None):  # on MAVSDK's thread
            try:
                loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(result))
            except RuntimeError:  # the loop is gone: nobody waits any more
                pass

        start_async(done)
        try:
            result = await asyncio.wait_for(fut, timeout_s)
        except asyncio.TimeoutError:
            return CommandResult(False, f"no answer within {timeout_s:g} s")
        name = getattr(result, "name", str(result))
        return CommandResult(result == ok_value, name)

    async def start_offboard(self) -> CommandResult:
        from mavsdk.plugins.offboard import OffboardResult

        if self._off is None or self._closed:
            return CommandResult(False, "link closed")
        return await self._await_result(self._off._plugin.start_async, OffboardResult.SUCCESS,
                                        self.cfg.command_timeout_s)

    async def stop_offboard(self, timeout_s: float | None = None, then: str = "HOLD") -> CommandResult:
        """Stop commanding, then offboard stop (PX4 -> HOLD), and for ``then`` LAND / RTL MAVSDK's
        action land / return_to_launch after it (offboard stop first: until it, MAVSDK itself keeps
        re-sending our last setpoint)."""
        from mavsdk.plugins.action import ActionResult
        from mavsdk.plugins.offboard import OffboardResult

        self.disable_commanding()
        if self._off is None or self._act is None or self._closed:
            return CommandResult(False, "link closed")
        timeout_s = timeout_s or self.cfg.command_timeout_s
        res = await self._await_result(self._off._plugin.stop_async, OffboardResult.SUCCESS, timeout_s)
        if then == "LAND":
            return await self._await_result(self._act._plugin.land_async, ActionResult.SUCCESS, timeout_s)
        if then == "RTL":
            return await self._await_result(self._act._plugin.return_to_launch_async, ActionResult.SUCCESS, timeout_s)
        return res

    def emergency_stop(self, timeout_s: float | None = None) -> CommandResult:
        """From any thread: stop commanding at once, then ask PX4 for HOLD (waits up to ``timeout_s``,
        default ``link.command_timeout_s``, on an Event: never inside MAVSDK)."""
        from mavsdk.plugins.offboard import OffboardResult

        self.disable_commanding()
        off = self._off
        if off is None or self._closed:
            return CommandResult(False, "link closed")
        done = threading.Event()
        out: list = []

        def answered(result, _ud=None):
            out.append(result)
            done.set()

        self._waiters.add(done)  # close() wakes it: a stop never waits on a link being torn down
        try:
            off._plugin.stop_async(answered)
            if not done.wait(self.cfg.command_timeout_s if timeout_s is None else timeout_s):
                return CommandResult(False, "no answer")
        except Exception as e:  # destroyed meanwhile
            return CommandResult(False, str(getattr(e, "result", e)))
        finally:
            self._waiters.discard(done)
        if not out:
            return CommandResult(False, "link closed")
        return CommandResult(out[0] == OffboardResult.SUCCESS, getattr(out[0], "name", str(out[0])))

    async def arm(self) -> CommandResult:
        from mavsdk.plugins.action import ActionResult

        if self._act is None or self._closed:
            return CommandResult(False, "link closed")
        return await self._await_result(self._act._plugin.arm_async, ActionResult.SUCCESS, self.cfg.command_timeout_s)

    # ------------------------------------------------------------------ teardown
    def close(self, wait_s: float = 1.0) -> None:
        """Destroy the plugins, then MAVSDK (its threads stop).  Waits up to ``wait_s`` for blocking
        calls in flight; past that the instance is left to the process exit (``leaked``)."""
        with self._cmd_lock:
            self._commanding = False
            if self._closed:
                return
            self._closed = True
        for ev in list(self._waiters):
            ev.set()
        with self._busy:
            self._busy.wait_for(lambda: self._in_flight == 0, timeout=wait_s)
            if self._in_flight:
                self.leaked = True
                log.warning("MAVSDK: %d blocking call(s) still in flight: the instance is left to the process exit",
                            self._in_flight)
                return
        for p in (self._off, self._act, self._param, self._tel):
            _RETIRED_CALLBACKS.extend(getattr(getattr(p, "_plugin", None), "_callbacks", ()))
        for p in (self._off, self._act, self._param, self._tel):
            try:
                if p is not None:
                    p.destroy()
            except Exception as e:  # teardown must go on
                log.debug("plugin destroy: %s", e)
        if self._mavsdk is not None:
            try:
                self._mavsdk.destroy()
            except Exception as e:
                log.debug("mavsdk destroy: %s", e)

