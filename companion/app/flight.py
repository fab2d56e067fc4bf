"""The app's parts and one control tick, whoever drives them.

:class:`FlightApp` holds the stages (camera, perception, tracker, command source), the prompt inbox,
the observers, the autopilot link and the :class:`~companion.app.core.FlightCore`.  Each tick
(:meth:`FlightApp.tick`, at ``controller.rate_hz`` on the app's :mod:`clock <companion.clock>`):
newest IMU sample -> ``tracker.predict(t, gyro)`` -> ``core.step`` (state machine, command source,
``limits.sanitize``) -> the core's actions, carried out here in order (send, enable / disable
sending, select / release the target, notify observers).  The actions that need the autopilot to
answer (OFFBOARD, arm, offboard stop) and the end of the flight are returned to the driver, which
answers with events (:meth:`FlightApp.post` from any thread, or :meth:`FlightApp.handle` on the
driver's own).  Two drivers: :class:`companion.app.supervisor.App` (real time: asyncio + MAVSDK,
camera and perception threads; ``companion run``) and the lockstep simulator
(:mod:`companion.sim.drivers.lockstep`), which calls ``tick`` and the perception stage on
simulated time.

Without camera / perception / tracker a prompt just selects "a target" and the command source
(HoverHold) flies: the simplest honest pipeline.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import threading

import numpy as np

from companion.app import core as C
from companion.app.core import FlightCore, TickInputs
from companion.app.perception_worker import PerceptionStage
from companion.app.state import AppSnapshot, Counters, FlightState, effective_track_state
from companion.clock import MONOTONIC
from companion.config import Profile
from companion.io.prompt import BoxPrompt, PointPrompt, PromptInbox
from companion.messages import LinkStatus, TrackState

log = logging.getLogger("companion.app")

# What a driver must carry out (the rest happens inside tick()).
REQUESTS = (C.StartOffboard, C.CancelStart, C.Arm, C.StopOffboard, C.Finish)


class FlightApp:
    def __init__(self, profile: Profile, *, command_source, camera=None, perception=None, tracker=None,
                 inbox: PromptInbox | None = None, observers=(), connect_url: str | None = None,
                 link=None, clock=None):
        self.profile = profile
        self.clock = clock or MONOTONIC
        self.command_source = command_source
        self.camera, self.perception, self.tracker = camera, perception, tracker
        self.inbox = inbox or PromptInbox((profile.camera.width_px, profile.camera.height_px))
        self.observers = list(observers)
        if link is None:
            from companion.io.autopilot import AutopilotLink

            link = AutopilotLink(profile.link, connect_url, clock=self.clock)
        self.link = link
        self.counters = Counters()
        self.core = FlightCore(profile, command_source, self.counters)
        self.stage = PerceptionStage(self)
        self.tracker_lock = threading.Lock()
        self._events: collections.deque = collections.deque()  # from other threads: append / popleft
        self._requests: list = []
        self.selected = False
        self.pending_point: tuple[float, float] | None = None
        self.frame = self.detections = self.estimate = self.last_command = None
        self.last_frame_t_s = -math.inf
        self._last_imu_t = None

    # ------------------------------------------------------------------ public API
    @property
    def state(self) -> FlightState:
        return self.core.state

    @property
    def last_reason(self) -> str:
        return self.core.last_reason

    def add_observer(self, observer) -> None:
        self.observers.append(observer)

    def post(self, event) -> None:
        """Thread-safe: an event for the flight core, handled at the next tick."""
        self._events.append(event)

    def snapshot(self) -> AppSnapshot:
        link, c = self.link, self.counters
        now = self.clock.now()
        c.setpoints_sent = link.sent
        if self.camera is not None:
            c.frames_dropped = int(getattr(self.camera, "dropped", 0))
        return AppSnapshot(
            t_s=now, flight_state=self.state.value,
            track_state=effective_track_state(self.estimate, self.selected).value,
            offboard_active=self.core.engaged, armed=link.armed,
            link_ok=link.connected and link.telemetry_problem(now) is None, flight_mode=link.flight_mode,
            frame=self.frame, detections=self.detections, estimate=self.estimate, command=self.last_command,
            counters=c.as_dict(), last_reason=self.last_reason)

    # ------------------------------------------------------------------ plumbing
    def notify(self, name: str, *args) -> None:
        for obs in self.observers:
            fn = getattr(obs, name, None)
            if fn is None:
                continue
            try:
                fn(*args)
            except Exception as e:  # an observer must never take the flight down
                log.warning("observer %s.%s failed: %s", type(obs).__name__, name, e)

    def tracker_guard(self):
        """The app lock around a tracker call that may be slow (update, start) -- or
        none when the tracker is safe to ``predict`` concurrently (its own lock, held sub-ms): holding
        the app lock across its pixel work would make the IMU-rate predict skip (``predict_skipped``)."""
        return contextlib.nullcontext() if getattr(self.tracker, "concurrent_predict", False) else self.tracker_lock

    def link_status(self, now: float) -> LinkStatus:
        link = self.link
        return LinkStatus(connected=link.connected, telemetry_problem=link.telemetry_problem(now),
                          flight_mode=link.flight_mode, mode_changed_t_s=link.flight_mode_h.t_s, armed=link.armed)

    # ------------------------------------------------------------------ the tick
    def tick(self, now: float) -> list:
        """One control tick; -> the requests for the driver (see :data:`REQUESTS`)."""
        imu = self.link.imu()
        if imu is not None and imu.t_s != self._last_imu_t:
            self._last_imu_t = imu.t_s
            self.notify("on_imu", imu)
        prompts = tuple(self.inbox.take())
        est = self._predict(now, imu)
        events = []
        while self._events:
            events.append(self._events.popleft())
        has_pipeline = self.camera is not None and self.tracker is not None
        inp = TickInputs(imu=imu, link=self.link_status(now), estimate=est, selected=self.selected,
                         frame_age_s=(now - self.last_frame_t_s) if has_pipeline else None,
                         prompts=prompts, events=tuple(events))
        return self.apply(self.core.step(now, inp))

    def handle(self, event) -> list:
        """An event now, on the driver's thread; -> requests."""
        return self.apply(self.core.event(self.clock.now(), event))

    def drain(self) -> list:
        """The posted events now (outside a tick: the driver's shutdown); -> requests."""
        out = []
        while self._events:
            out += self.handle(self._events.popleft())
        return out

    def apply(self, step) -> list:
        """Carry out a core step's actions in order; -> what the driver must do."""
        outer = self._requests
        self._requests = []
        for a in step.actions:
            if isinstance(a, C.Transition):
                self.notify("on_state", a.old.value, a.new.value, a.reason, self.clock.now())
            elif isinstance(a, C.Send):
                self._send(a.command)
            elif isinstance(a, C.EnableCommanding):
                self.link.enable_commanding()
            elif isinstance(a, C.DisableCommanding):
                self.link.disable_commanding()
            elif isinstance(a, C.ReleaseTarget):
                self._release_target()
            elif isinstance(a, C.SelectTarget):
                self._select(a.prompt)
            else:
                self._requests.append(a)
        out, self._requests = self._requests, outer
        return out

    def _send(self, cmd) -> None:
        t_send = self.clock.now()
        age = t_send - float(cmd.t_s)
        max_age = self.profile.safety.command_max_age_s
        if not (age <= max_age):
            self._requests += self.apply(self.core.event(
                t_send, C.CommandRejected(f"command {age * 1e3:.0f} ms old (limit {max_age * 1e3:.0f} ms)")))
            return
        if self.link.send_attitude(cmd):
            self.last_command = cmd
            self.notify("on_command", cmd, t_send)

    def _predict(self, now, imu):
        trk = self.tracker
        if trk is None or not self.selected:
            return None if trk is None else self.estimate
        # Never wait on a long tracker.update in the perception thread: reuse the last estimate
        # (the controller extrapolates with its own dt) and count it.
        if not self.tracker_lock.acquire(timeout=0.002):
            self.counters.predict_skipped += 1
            return self.estimate
        try:
            est = trk.predict(now, None if imu is None else np.asarray(imu.gyro_frd_radps))
        except Exception as e:
            self.counters.tracker_errors += 1
            log.error("tracker predict failed: %s", e)
            return self.estimate
        finally:
            self.tracker_lock.release()
        self.estimate = est
        self.notify("on_estimate", est)
        return est

    # ------------------------------------------------------------------ target selection
    def _select(self, p) -> None:
        if self.tracker is None:
            self.selected = True
            log.info("target selected by %s (no tracker: the command source flies alone)", p)
        elif isinstance(p, PointPrompt):
            if self.perception is None:
                log.warning("point prompt ignored: no perception to find a box at it")
                return
            with self.tracker_lock:
                self.pending_point = (p.x_px, p.y_px)
        elif isinstance(p, BoxPrompt):
            frame = self.frame
            with self.tracker_guard():
                est = self.tracker.start(None if frame is None else frame.image_bgr, self.detections, p)
            self.selected = est.state != TrackState.IDLE
            self.estimate = est

    def _release_target(self) -> None:
        self.selected = False
        self.pending_point = None
        if self.tracker is not None:
            try:
                with self.tracker_lock:
                    self.tracker.release()
            except Exception as e:
                log.error("tracker release failed: %s", e)
        self.estimate = None
