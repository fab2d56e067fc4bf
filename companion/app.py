"""The asyncio supervisor: connect, stream setpoints at the controller rate, and always end safe.

Each tick (``controller.rate_hz``, absolute deadlines on ``time.monotonic()``, no drift): newest
IMU sample -> ``tracker.predict(t, gyro)`` -> ``command_source.step(estimate, imu, t)`` ->
``limits.sanitize`` -> ``AutopilotLink.send_attitude``.  Perception runs in a worker thread
(newest frame -> ``perception.process`` -> ``tracker.update``), the tracker behind a lock.  With no
camera / perception / tracker a prompt just selects "a target" and the command source (HoverHold)
flies: the simplest honest pipeline.

Safety (what the app promises; states in :mod:`companion.app_state`):
* OFFBOARD is requested only after ``safety.pre_offboard_stream_s`` of streamed setpoints
  ("pilot": never requested, the app waits for the pilot to switch).  A refusal is reported
  (state reason, ``offboard_refused``) and the app stops streaming; it never retries by itself.
* Every command is sanitised (finite, unit q, tilt and thrust limits) and must be younger than
  ``safety.command_max_age_s``.  A watchdog THREAD checks the freshness of what was last sent:
  when the loop stalls (a blocking command source, anything) it disables sending and asks PX4
  for HOLD, so MAVSDK's 20 Hz re-send of the last setpoint never keeps flying it.
* Heartbeat loss, stale or non-finite telemetry, a command source that raises: stop commanding,
  hand back (offboard stop -> HOLD).  The pilot leaving OFFBOARD: yield, never switch back.
* SIGTERM / SIGINT: hand back if engaged, destroy MAVSDK, ``run()`` returns 0 (well under 2 s).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import signal
import threading
import time

import numpy as np

from companion.app_offboard import AppOffboard
from companion.app_workers import AppWorkers
from companion.app_state import COMMANDING, ENGAGED, AppSnapshot, Counters, FlightState, effective_track_state
from companion.config import Profile
from companion.control.hover import HoverHold
from companion.control.limits import sanitize
from companion.io.autopilot import AutopilotLink, LinkError
from companion.io.prompt import BoxPrompt, PointPrompt, PromptInbox, Release
from companion.messages import TrackState

log = logging.getLogger("companion.app")
S = FlightState


class App(AppWorkers, AppOffboard):
    def __init__(self, profile: Profile, *, command_source, camera=None, perception=None, tracker=None,
                 inbox: PromptInbox | None = None, observers=(), connect_url: str | None = None,
                 link: AutopilotLink | None = None, handle_signals: bool = True):
        self.profile = profile
        self.command_source = command_source
        self.camera, self.perception, self.tracker = camera, perception, tracker
        self.inbox = inbox or PromptInbox((profile.camera.width_px, profile.camera.height_px))
        self.observers = list(observers)
        self.link = link or AutopilotLink(profile.link, connect_url)
        self.handle_signals = handle_signals
        self.counters = Counters()
        self.state = S.CONNECTING
        self.last_reason = "start"
        self._pre_stream = HoverHold(profile.controller, source="pre-offboard hover")
        self._level_out = HoverHold(profile.controller, source="level-out")
        self._tracker_lock = threading.Lock()
        self._stop_reason: str | None = None
        self._stop_event: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._threads_stop = threading.Event()
        self._selected = False
        self._pending_point: tuple[float, float] | None = None
        self._engaged = False  # OFFBOARD granted and not yet handed back (read by the watchdog thread)
        self._seen_offboard = False
        self._engaged_t = 0.0
        self._stream_t0 = 0.0
        self._lost_t = 0.0
        self._start_task: asyncio.Task | None = None
        self._arm_task: asyncio.Task | None = None
        self._handback_task: asyncio.Task | None = None
        self._watchdog_reason: str | None = None
        self._frame = self._dets = self._estimate = self._last_cmd = None
        self._last_frame_t = -math.inf
        self._last_imu_t = None
        self._last_mode = "UNKNOWN"

    # ------------------------------------------------------------------ public API
    def add_observer(self, observer) -> None:
        self.observers.append(observer)

    def request_stop(self, reason: str = "stop requested") -> None:
        """Thread-safe: the loop hands back (if engaged) and ``run()`` returns."""
        if self._stop_reason is None:
            self._stop_reason = reason
        loop, ev = self._loop, self._stop_event
        if loop is not None and ev is not None and not loop.is_closed():
            loop.call_soon_threadsafe(ev.set)

    def snapshot(self) -> AppSnapshot:
        link = self.link
        now = time.monotonic()
        c = self.counters
        c.setpoints_sent = link.sent
        if self.camera is not None:
            c.frames_dropped = int(getattr(self.camera, "dropped", 0))
        return AppSnapshot(
            t_s=now, flight_state=self.state.value,
            track_state=effective_track_state(self._estimate, self._selected).value,
            offboard_active=self._engaged, armed=link.armed,
            link_ok=link.connected and link.telemetry_problem(now) is None, flight_mode=link.flight_mode,
            frame=self._frame, detections=self._dets, estimate=self._estimate, command=self._last_cmd,
            counters=c.as_dict(), last_reason=self.last_reason)

    # ------------------------------------------------------------------ plumbing
    def _notify(self, name: str, *args) -> None:
        for obs in self.observers:
            fn = getattr(obs, name, None)
            if fn is None:
                continue
            try:
                fn(*args)
            except Exception as e:  # an observer must never take the flight down
                log.warning("observer %s.%s failed: %s", type(obs).__name__, name, e)

    def _transition(self, new: FlightState, reason: str) -> None:
        old = self.state
        if old == new:
            return
        self.state, self.last_reason = new, reason
        lvl = logging.WARNING if new in (S.HANDING_BACK, S.LOST) else logging.INFO
        log.log(lvl, "%s -> %s: %s", old.value, new.value, reason)
        self._notify("on_state", old.value, new.value, reason, time.monotonic())

    # ------------------------------------------------------------------ run
    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        if self._stop_reason is not None:
            self._stop_event.set()
        installed = []
        if self.handle_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                try:
                    self._loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
                    installed.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass
        code = 0
        try:
            self._transition(S.CONNECTING, f"connecting to {self.link.url}")
            connect = asyncio.ensure_future(self.link.connect())
            stop_wait = asyncio.ensure_future(self._stop_event.wait())
            await asyncio.wait({connect, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
            stop_wait.cancel()
            if not connect.done():
                connect.cancel()
                self._transition(S.DONE, f"stopped while connecting ({self._stop_reason})")
                return 0
            try:
                connect.result()
            except LinkError as e:
                log.error("%s", e)
                self._transition(S.DONE, f"link error: {e}")
                return 2
            # Everything allocated so far (torch, numpy, MAVSDK, the test runner...) is permanent:
            # freezing it keeps full collections from scanning it (43-85 ms gen2 pauses measured
            # in a pytest process, enough to trip the 100 ms command watchdog).
            gc.collect()
            gc.freeze()
            self._start_threads()
            self._transition(S.WAITING_FOR_TARGET, "autopilot connected")
            await self._control_loop()
        finally:
            await self._shutdown()
            for sig in installed:
                self._loop.remove_signal_handler(sig)
        return code

    async def _shutdown(self) -> None:
        reason = self._stop_reason or "shutdown"
        if self._handback_task is not None and not self._handback_task.done():
            try:
                await asyncio.wait_for(asyncio.shield(self._handback_task), 0.5)
            except (asyncio.TimeoutError, Exception):
                pass
        if self._engaged:
            self.link.disable_commanding()
            self._transition(S.HANDING_BACK, f"{reason}: offboard stop -> HOLD")
            res = await self.link.stop_offboard(timeout_s=0.8)  # SIGTERM -> exit within 2 s, even on a dead link
            self._engaged = False
            if not res.ok:
                self.counters.handback_failures += 1
                log.error("hand-back on shutdown failed (%s): PX4's offboard-loss failsafe takes over", res.reason)
        self.link.disable_commanding()
        for t in (self._start_task, self._arm_task):
            if t is not None and not t.done():
                t.cancel()
        self._threads_stop.set()
        for t in getattr(self, "_threads", []):
            t.join(timeout=0.5)
        if self.camera is not None:
            try:
                self.camera.close()
            except Exception as e:
                log.warning("camera close: %s", e)
        self.link.close()
        self._transition(S.DONE, reason)

    # ------------------------------------------------------------------ the tick
    def _tick(self, now: float) -> None:
        link = self.link
        imu = link.imu()
        if imu is not None and imu.t_s != self._last_imu_t:
            self._last_imu_t = imu.t_s
            self._notify("on_imu", imu)
        mode = link.flight_mode
        if mode != self._last_mode:
            log.info("PX4 flight mode %s -> %s", self._last_mode, mode)
            self._last_mode = mode
        self._handle_prompts()
        est = self._predict(now, imu)
        track = effective_track_state(est, self._selected)
        if self.camera is not None and self.tracker is not None and self._selected:
            lost_for = now - self._last_frame_t
            if lost_for > self.profile.tracker.coast_timeout_s:
                track = TrackState.LOST  # camera loss: no frame for longer than the coast budget
        if self._watchdog_reason is not None:
            reason, self._watchdog_reason = self._watchdog_reason, None
            self.counters.watchdog_trips += 1
            if self.state in COMMANDING:
                self._engaged = False  # the watchdog thread requested HOLD itself
                self._begin_handback(reason, request_hold=False)
                return
        st = self.state
        if st in (S.HANDING_BACK, S.DONE, S.CONNECTING):
            return
        if st in COMMANDING:
            problem = self._link_problem(now, imu)
            if problem is not None:
                self._begin_handback(problem)
                return
        if st in ENGAGED and self._pilot_check(now):
            return
        if st == S.WAITING_FOR_TARGET:
            self._waiting(now, track)
        elif st == S.ARMED_STREAMING:
            if track in (TrackState.IDLE, TrackState.LOST):
                link.disable_commanding()
                self._cancel_start()
                self._transition(S.WAITING_FOR_TARGET, f"target {track.value} before OFFBOARD")
                return
            if (self.profile.safety.offboard_request == "auto" and self._start_task is None
                    and now - self._stream_t0 >= self.profile.safety.pre_offboard_stream_s):
                self.counters.offboard_requests += 1
                log.info("requesting OFFBOARD after %.2f s of setpoints", now - self._stream_t0)
                self._start_task = asyncio.ensure_future(self._start_offboard())
            elif self.profile.safety.offboard_request == "pilot" and link.flight_mode == "OFFBOARD":
                self._engage(now, "pilot switched to OFFBOARD")
            if self.state == S.ARMED_STREAMING:
                self._command(self._pre_stream, est, imu, now)
        elif st in (S.OFFBOARD_TRACKING, S.COASTING):
            if track == TrackState.LOST or track == TrackState.IDLE:
                self._lost_t = now
                self._level_out.reset()
                self._transition(S.LOST, f"target {track.value}: level at hover for {self.profile.safety.level_out_s:g} s")
                self._command(self._level_out, est, imu, now)
                return
            if st == S.OFFBOARD_TRACKING and track == TrackState.COASTING:
                self._transition(S.COASTING, "target not seen: coasting on the EKF prediction")
            elif st == S.COASTING and track == TrackState.TRACKING:
                self._transition(S.OFFBOARD_TRACKING, "target re-acquired")
            self._command(self.command_source, est, imu, now)
        elif st == S.LOST:
            if now - self._lost_t >= self.profile.safety.level_out_s:
                self._begin_handback("target lost: level-out done")
            else:
                self._command(self._level_out, est, imu, now)

    def _predict(self, now, imu):
        trk = self.tracker
        if trk is None or not self._selected:
            return None if trk is None else self._estimate
        # Never wait on a long tracker.update in the perception thread: reuse the last estimate
        # (the controller extrapolates with its own dt) and count it.
        if not self._tracker_lock.acquire(timeout=0.002):
            self.counters.predict_skipped += 1
            return self._estimate
        try:
            est = trk.predict(now, None if imu is None else np.asarray(imu.gyro_frd_radps))
        except Exception as e:
            self.counters.tracker_errors += 1
            log.error("tracker predict failed: %s", e)
            return self._estimate
        finally:
            self._tracker_lock.release()
        self._estimate = est
        self._notify("on_estimate", est)
        return est

    def _link_problem(self, now, imu, count: bool = True) -> str | None:
        link, c = self.link, self.counters
        if not link.connected:
            c.link_losses += count
            return f"autopilot heartbeat lost (> {self.profile.link.heartbeat_lost_s:g} s)"
        p = link.telemetry_problem(now)
        if p is None and (imu is None or not imu.is_finite()):
            p = "non-finite attitude / rate telemetry"
        if p is not None:
            c.telemetry_stale += count
        return p

    def _pilot_check(self, now: float) -> bool:
        mode = self.link.flight_mode
        if mode == "OFFBOARD":
            self._seen_offboard = True
            return False
        # a mode change after the start was accepted (even one we polled too late to see
        # OFFBOARD in between) is the pilot / PX4 taking over
        if self._seen_offboard or self.link.flight_mode_h.t_s > self._engaged_t:
            self.counters.pilot_takeovers += 1
            self._yield(f"PX4 left OFFBOARD (now {mode}): the pilot / PX4 has control, yielding")
            return True
        if now - self._engaged_t > 3.0:
            self._yield(f"PX4 never reported OFFBOARD after the start was accepted (mode {mode})")
            return True
        return False

    def _yield(self, reason: str) -> None:
        """The pilot (or PX4's failsafe) took over: stop commanding, no mode request, no re-engage."""
        self.link.disable_commanding()
        self._engaged = False
        self._release_target()
        self._after_handback(reason)

    def _waiting(self, now: float, track: TrackState) -> None:
        if track != TrackState.TRACKING or self._link_problem(now, self.link.imu(), count=False) is not None:
            return
        if self.profile.safety.arm and not self.link.armed:
            if self._arm_task is None:
                self._arm_task = asyncio.ensure_future(self._arm())
            return
        self._stream_t0 = now
        self._start_task = None
        self._pre_stream.reset()
        self.command_source.reset()
        self.link.enable_commanding()
        self._transition(S.ARMED_STREAMING, "target selected: streaming hover setpoints before OFFBOARD")
        self._command(self._pre_stream, self._estimate, self.link.imu(), now)

    def _handle_prompts(self) -> None:
        for p in self.inbox.take():
            self.counters.prompts += 1
            if isinstance(p, Release):
                if self.state in COMMANDING:
                    self._begin_handback("operator released the target")
                else:
                    self._release_target()
            elif self.state in (S.HANDING_BACK, S.DONE):
                log.warning("prompt %s ignored while %s", p, self.state.value)
            elif self.tracker is None:
                self._selected = True
                log.info("target selected by %s (no tracker: the command source flies alone)", p)
            elif isinstance(p, PointPrompt):
                if self.perception is None:
                    log.warning("point prompt ignored: no perception to find a box at it")
                    continue
                with self._tracker_lock:
                    self._pending_point = (p.x_px, p.y_px)
            elif isinstance(p, BoxPrompt):
                frame = self._frame
                with self._tracker_guard():
                    est = self.tracker.select_box(np.asarray(p.box_xywh_px, float), self._dets,
                                                  **self._image_kw(self.tracker.select_box, frame))
                self._selected = est.state != TrackState.IDLE
                self._estimate = est

    def _command(self, source, est, imu, now: float) -> None:
        if imu is None:
            self._begin_handback("no telemetry to command from")
            return
        try:
            cmd = source.step(est, imu, now)
        except Exception as e:
            self.counters.rejected_commands += 1
            self._begin_handback(f"command source {type(source).__name__} raised {type(e).__name__}: {e}")
            return
        c = self.profile.controller
        safe = sanitize(cmd, c.thrust_min_01, c.thrust_max_01, c.tilt_max_deg) if cmd is not None else None
        if safe is None:
            self.counters.rejected_commands += 1
            self._begin_handback(f"non-finite command from {type(source).__name__}: never sent")
            return
        t_send = time.monotonic()
        age = t_send - float(cmd.t_s)
        if not (age <= self.profile.safety.command_max_age_s):
            self.counters.rejected_commands += 1
            self._begin_handback(f"command {age * 1e3:.0f} ms old (limit {self.profile.safety.command_max_age_s * 1e3:.0f} ms)")
            return
        if self.link.send_attitude(safe):
            self._last_cmd = safe
            self._notify("on_command", safe, t_send)
