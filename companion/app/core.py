"""The flight core: the state machine and every per-tick decision, pure and synchronous.

::

    core = FlightCore(profile, command_source)
    step = core.step(now, TickInputs(imu, link_status, estimate, selected, frame_age_s, prompts, events))
    for action in step.actions: ...          # the driver carries them out, in order

Nothing here reads a clock, sleeps, locks or touches a socket.  Time arrives as ``now``; the world
as :class:`TickInputs`; what happened meanwhile (the answer to an OFFBOARD request, a watchdog trip,
a command too old to send) as events; and what the core wants done leaves as actions that a driver
executes in order: the real-time supervisor (asyncio + MAVSDK, :mod:`companion.app.supervisor`)
or the lockstep simulator (:mod:`companion.sim.drivers.lockstep`).  The command sources (the visual
controller and the two hover holds) are synchronous objects the core calls itself: which one flies
is a state decision.  Tests drive every transition with plain calls.

Its inputs and outputs are the values of :mod:`companion.app.signals` (re-exported here).

What the core promises (the app's safety rules, states in :mod:`companion.app.state`):

* OFFBOARD is requested once per streaming phase, after ``safety.pre_offboard_stream_s`` of
  setpoints ("pilot": never; it waits for the pilot's switch).  A refusal is reported
  (``offboard_refused``), sending stops, the target is released; it never retries by itself.
* Every command is sanitised (finite, unit q, tilt and thrust limits) before it becomes a
  :class:`Send`; a source that raises or returns garbage ends in a hand-back.
* Lost heartbeat, stale or non-finite telemetry, no telemetry to command from, a watchdog trip, a
  rejected command, the operator's release, the target lost: stop sending FIRST
  (:class:`DisableCommanding`), then ask PX4 for HOLD (:class:`StopOffboard`) only when OFFBOARD
  is ours.  A lost target follows ``safety.target_lost_sequence``: an optional level-out
  ("hold", ``level_out_s``: a target the tracker re-acquires meanwhile is flown on), then HOLD,
  LAND or RTL (a refused LAND / RTL: HOLD); never an endless hover in OFFBOARD.  The pilot (or PX4's failsafe) leaving OFFBOARD: yield, never request a mode.
* Stop (:meth:`shutdown`): hand back if engaged, then DONE.
"""

from __future__ import annotations

import logging
import math

from companion.app.signals import (  # noqa: F401  (re-exported: the core's vocabulary)
    Action,
    Arm,
    ArmResult,
    CancelStart,
    CommandRejected,
    DisableCommanding,
    EnableCommanding,
    Event,
    Fault,
    Finish,
    HoldResult,
    LinkFailed,
    LinkReady,
    OffboardResult,
    ReleaseTarget,
    SelectTarget,
    Send,
    Step,
    StartOffboard,
    StopOffboard,
    TickInputs,
    Transition,
    WatchdogTrip,
)
from companion.app.state import COMMANDING, ENGAGED, Counters, FlightState, effective_track_state
from companion.config import Profile
from companion.control.hover import HoverHold
from companion.control.limits import sanitize
from companion.io.prompt import Release
from companion.messages import ImuSample, LinkStatus, TargetEstimate, TrackState

log = logging.getLogger("companion.app")
S = FlightState

# PX4 reports OFFBOARD within a heartbeat of accepting it; this long without it = it never did.
OFFBOARD_CONFIRM_S = 3.0
SHUTDOWN_HOLD_TIMEOUT_S = 0.8  # SIGTERM -> exit within 2 s, even on a dead link


# ---------------------------------------------------------------------------------------- the core
class FlightCore:
    def __init__(self, profile: Profile, command_source, counters: Counters | None = None):
        self.profile = profile
        self.command_source = command_source
        self.counters = counters if counters is not None else Counters()
        self.state = S.CONNECTING
        self.last_reason = "start"
        self.engaged = False  # OFFBOARD granted and not yet handed back
        self.hover_thrust_01: float | None = None  # what flies, set at LinkReady
        self._pre_stream = HoverHold(profile.controller, source="pre-offboard hover")
        self._level_out = HoverHold(profile.controller, source="level-out")
        self._seen_offboard = False
        self._engaged_t = 0.0
        self._stream_t0 = 0.0
        self._lost_t = 0.0
        self._start_pending = False
        self._start_requested = False
        self._arm_pending = False
        self._hold_pending: str | None = None  # purpose of the StopOffboard in flight
        self._hold_then = "HOLD"  # and the mode it asks for
        self._handback_reason = ""
        self._last_mode = "UNKNOWN"
        self._acts: list = []
        self._settled = False  # this step ended a flight phase: no more decisions in it
        self._track = TrackState.IDLE
        self._est: TargetEstimate | None = None

    # ------------------------------------------------------------------ entry points
    def step(self, now: float, inp: TickInputs) -> Step:
        """One control tick at ``now``."""
        self._begin()
        for ev in inp.events:
            self._event(now, ev)
        mode = inp.link.flight_mode
        if mode != self._last_mode:
            log.info("PX4 flight mode %s -> %s", self._last_mode, mode)
            self._last_mode = mode
        self._est = inp.estimate
        self._track = effective_track_state(inp.estimate, inp.selected)
        if inp.selected and inp.frame_age_s is not None and inp.frame_age_s > self.profile.tracker.coast_timeout_s:
            self._track = TrackState.LOST  # camera loss: no frame for longer than the coast budget
        self._prompts(inp.prompts)
        if not self._settled:
            self._dispatch(now, inp)
        return self._end()

    def event(self, now: float, ev) -> Step:
        """Handle one event now (outside a tick)."""
        self._begin()
        self._event(now, ev)
        return self._end()

    def shutdown(self, now: float, reason: str) -> Step:
        """The orderly stop: stop sending; if OFFBOARD is ours, HANDING_BACK and offboard stop."""
        self._begin()
        self._do(DisableCommanding())
        self._cancel_start()
        if self.engaged:
            self._transition(S.HANDING_BACK, f"{reason}: offboard stop -> HOLD")
            if self._hold_pending is None:
                self._hold("shutdown", SHUTDOWN_HOLD_TIMEOUT_S)
            else:  # MAVSDK is still re-sending that one: a second request could only add waiting
                log.warning("stopping with the offboard stop (%s) unanswered: PX4's offboard-loss failsafe "
                            "takes over if it never lands", self._hold_pending)
        return self._end()

    def finish(self, reason: str) -> Step:
        """After the driver's teardown: DONE."""
        self._begin()
        self._transition(S.DONE, reason)
        return self._end()

    # ------------------------------------------------------------------ plumbing
    def _begin(self) -> None:
        self._acts = []
        self._settled = False

    def _end(self) -> Step:
        acts, self._acts = self._acts, []
        return Step(self.state, acts)

    def _do(self, action) -> None:
        self._acts.append(action)

    def _transition(self, new: FlightState, reason: str) -> None:
        old = self.state
        if old == new:
            return
        self.state, self.last_reason = new, reason
        lvl = logging.WARNING if new in (S.HANDING_BACK, S.LOST) else logging.INFO
        log.log(lvl, "%s -> %s: %s", old.value, new.value, reason)
        self._do(Transition(old, new, reason))
        if new in (S.WAITING_FOR_TARGET, S.HANDING_BACK, S.DONE):
            self._settled = True

    def _hold(self, purpose: str, timeout_s: float | None = None, then: str = "HOLD") -> None:
        self._hold_pending = purpose
        self._hold_then = then
        self._do(StopOffboard(purpose, timeout_s, then))

    # ------------------------------------------------------------------ events
    def _event(self, now: float, ev) -> None:
        c = self.counters
        if isinstance(ev, LinkReady):
            if self.state == S.CONNECTING:
                hover = ev.hover_thrust_01 if ev.hover_thrust_01 is not None else self.profile.controller.hover_thrust_01
                if hover is None:  # never fly on a guessed hover thrust
                    self._transition(S.DONE, "no hover thrust: PX4's MPC_THR_HOVER not read and none pinned")
                    self._do(Finish(self.last_reason))
                    return
                for src in (self._pre_stream, self._level_out, self.command_source):
                    setter = getattr(src, "set_hover_thrust", None)
                    if setter is not None:
                        setter(hover)
                self.hover_thrust_01 = float(hover)
                self._transition(S.WAITING_FOR_TARGET, ev.reason)
        elif isinstance(ev, LinkFailed):
            self._transition(S.DONE, ev.reason)
        elif isinstance(ev, OffboardResult):
            self._offboard_result(ev)
        elif isinstance(ev, ArmResult):
            self._arm_pending = False
            if not ev.ok:
                c.arm_failures += 1
                self._release_target()
                log.error("arming refused (%s): target released", ev.reason)
        elif isinstance(ev, HoldResult):
            self._hold_result(ev)
        elif isinstance(ev, WatchdogTrip):
            c.watchdog_trips += 1
            if self.state in COMMANDING:
                self.engaged = False  # the watchdog requested HOLD itself
                self._begin_handback(ev.reason, request_hold=False)
        elif isinstance(ev, CommandRejected):
            c.rejected_commands += 1
            self._begin_handback(ev.reason)
        elif isinstance(ev, Fault):
            self._begin_handback(ev.reason)
        else:
            raise TypeError(f"unknown flight-core event {ev!r}")

    def _offboard_result(self, ev: OffboardResult) -> None:
        self._start_pending = False
        if self.state != S.ARMED_STREAMING:
            if ev.ok:  # we gave up meanwhile: do not leave PX4 in OFFBOARD without us
                log.warning("OFFBOARD granted after the app gave up: offboard stop -> HOLD")
                self._hold("cleanup")
            return
        if ev.ok:
            self._engage(ev.t_s, "OFFBOARD accepted by PX4")
        else:
            self.counters.offboard_refused += 1
            self._do(DisableCommanding())
            self._release_target()
            log.error("OFFBOARD refused by the autopilot (%s): not retrying; PX4 keeps its mode", ev.reason)
            self._transition(S.WAITING_FOR_TARGET, f"offboard refused by the autopilot: {ev.reason}")

    def _hold_result(self, ev: HoldResult) -> None:
        self._hold_pending = None
        if ev.purpose == "cleanup":
            return
        if not ev.ok and ev.purpose == "handback" and self._hold_then != "HOLD":
            # PX4 refused LAND / RTL (no position estimate, no home): still leave OFFBOARD, to HOLD
            self.counters.handback_failures += 1
            log.error("PX4 refused %s (%s): offboard stop -> HOLD instead", self._hold_then, ev.reason)
            self._hold("handback")
            return
        if not ev.ok:
            self.counters.handback_failures += 1
            if ev.purpose == "shutdown":
                log.error("hand-back on shutdown failed (%s): PX4's offboard-loss failsafe takes over", ev.reason)
            else:
                log.error("offboard stop -> HOLD failed (%s); no setpoints are sent, so PX4's offboard-loss "
                          "failsafe takes over", ev.reason)
        self.engaged = False
        if ev.purpose == "handback":
            self._after_handback(f"handed back to PX4 ({self._handback_reason})")

    @property
    def hold_pending(self) -> bool:
        return self._hold_pending is not None

    # ------------------------------------------------------------------ prompts
    def _prompts(self, prompts) -> None:
        for p in prompts:
            self.counters.prompts += 1
            if isinstance(p, Release):
                if self.state in COMMANDING:
                    self._begin_handback("operator released the target")
                else:
                    self._release_target()
            elif self.state in (S.HANDING_BACK, S.DONE):
                log.warning("prompt %s ignored while %s", p, self.state.value)
            else:
                self._do(SelectTarget(p))

    # ------------------------------------------------------------------ the tick
    def _dispatch(self, now: float, inp: TickInputs) -> None:
        st, track, est, imu = self.state, self._track, self._est, inp.imu
        if st in (S.HANDING_BACK, S.DONE, S.CONNECTING):
            return
        if st in COMMANDING:
            problem = self._link_problem(inp.link, imu)
            if problem is not None:
                self._begin_handback(problem)
                return
        if st in ENGAGED and self._pilot_check(now, inp.link):
            return
        safety = self.profile.safety
        if st == S.WAITING_FOR_TARGET:
            self._waiting(now, inp)
        elif st == S.ARMED_STREAMING:
            if track in (TrackState.IDLE, TrackState.LOST):
                self._do(DisableCommanding())
                self._cancel_start()
                self._transition(S.WAITING_FOR_TARGET, f"target {track.value} before OFFBOARD")
                return
            if (safety.offboard_request == "auto" and not self._start_requested
                    and now - self._stream_t0 >= safety.pre_offboard_stream_s):
                self.counters.offboard_requests += 1
                log.info("requesting OFFBOARD after %.2f s of setpoints", now - self._stream_t0)
                self._start_requested = self._start_pending = True
                self._do(StartOffboard())
            elif safety.offboard_request == "pilot" and inp.link.flight_mode == "OFFBOARD":
                self._engage(now, "pilot switched to OFFBOARD")
            if self.state == S.ARMED_STREAMING:
                self._command(self._pre_stream, est, imu, now)
        elif st in (S.OFFBOARD_TRACKING, S.COASTING):
            if track in (TrackState.LOST, TrackState.IDLE):
                self._lost_t = now
                self._level_out.reset()
                if safety.target_lost_sequence[0] != "hold":
                    self._transition(S.LOST, f"target {track.value}")
                    self._lost_exit()
                    return
                self._transition(S.LOST, f"target {track.value}: level at hover for {safety.level_out_s:g} s")
                self._command(self._level_out, est, imu, now)
                return
            if st == S.OFFBOARD_TRACKING and track == TrackState.COASTING:
                self._transition(S.COASTING, "target not seen: coasting on the EKF prediction")
            elif st == S.COASTING and track == TrackState.TRACKING:
                self._transition(S.OFFBOARD_TRACKING, "target re-acquired")
            self._command(self.command_source, est, imu, now)
        elif st == S.LOST:
            if track == TrackState.TRACKING:
                # the level-out is the wait for the target: a re-acquisition inside it flies on (the
                # tracker's LOST search is appearance-only, over the whole image)
                self.counters.reacquired_in_level_out += 1
                self._transition(S.OFFBOARD_TRACKING, "target re-acquired during the level-out")
                self._command(self.command_source, est, imu, now)
            elif now - self._lost_t >= safety.level_out_s:
                self._lost_exit("level-out done")
            else:
                self._command(self._level_out, est, imu, now)

    def _lost_exit(self, after: str = "") -> None:
        """The loss sequence's way out of OFFBOARD (safety.target_lost_sequence[-1])."""
        how = self.profile.safety.target_lost_sequence[-1]
        then = {"handback": "HOLD", "land": "LAND", "rtl": "RTL"}[how]
        reason = "target lost" + (f": {after}" if after else "")
        self._begin_handback(reason if then == "HOLD" else f"{reason}: PX4 {then}", then=then)

    def _link_problem(self, link: LinkStatus, imu: ImuSample | None, count: bool = True) -> str | None:
        c = self.counters
        if not link.connected:
            c.link_losses += count
            return f"autopilot heartbeat lost (> {self.profile.link.heartbeat_lost_s:g} s)"
        p = link.telemetry_problem
        if p is None and (imu is None or not imu.is_finite()):
            p = "non-finite attitude / rate telemetry"
        if p is not None:
            c.telemetry_stale += count
        return p

    def _pilot_check(self, now: float, link: LinkStatus) -> bool:
        mode = link.flight_mode
        if mode == "OFFBOARD":
            self._seen_offboard = True
            return False
        # a mode change after the start was accepted (even one we polled too late to see
        # OFFBOARD in between) is the pilot / PX4 taking over
        if self._seen_offboard or link.mode_changed_t_s > self._engaged_t:
            self.counters.pilot_takeovers += 1
            self._yield(f"PX4 left OFFBOARD (now {mode}): the pilot / PX4 has control, yielding")
            return True
        if now - self._engaged_t > OFFBOARD_CONFIRM_S:
            self._yield(f"PX4 never reported OFFBOARD after the start was accepted (mode {mode})")
            return True
        return False

    def _waiting(self, now: float, inp: TickInputs) -> None:
        if self._track != TrackState.TRACKING or self._link_problem(inp.link, inp.imu, count=False) is not None:
            return
        if self.profile.safety.arm and not inp.link.armed:
            if not self._arm_pending:
                self._arm_pending = True
                self._do(Arm())
            return
        self._stream_t0 = now
        self._start_requested = self._start_pending = False
        self._pre_stream.reset()
        self.command_source.reset()
        self._do(EnableCommanding())
        self._transition(S.ARMED_STREAMING, "target selected: streaming hover setpoints before OFFBOARD")
        self._command(self._pre_stream, self._est, inp.imu, now)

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
        if safe is None or not math.isfinite(float(cmd.t_s)):
            self.counters.rejected_commands += 1
            self._begin_handback(f"non-finite command from {type(source).__name__}: never sent")
            return
        self._do(Send(safe))

    # ------------------------------------------------------------------ engaging and handing back
    def _engage(self, t_s: float, reason: str) -> None:
        self.engaged, self._seen_offboard, self._engaged_t = True, False, t_s
        self.command_source.reset()
        self._transition(S.OFFBOARD_TRACKING, reason)

    def _cancel_start(self) -> None:
        if self._start_pending:
            self._do(CancelStart())
        self._start_pending = False

    def _release_target(self) -> None:
        self._do(ReleaseTarget())
        self._track, self._est = TrackState.IDLE, None

    def _yield(self, reason: str) -> None:
        """The pilot (or PX4's failsafe) took over: stop commanding, no mode request, no re-engage."""
        self._do(DisableCommanding())
        self.engaged = False
        self._release_target()
        self._after_handback(reason)

    def _begin_handback(self, reason: str, request_hold: bool = True, then: str = "HOLD") -> None:
        """Stop commanding NOW, then offboard stop -> HOLD, or LAND / RTL (when OFFBOARD is ours)."""
        self._do(DisableCommanding())
        self._cancel_start()
        if self.state in (S.HANDING_BACK, S.DONE):
            return
        was_engaged = self.engaged
        self.counters.handbacks += 1
        self._transition(S.HANDING_BACK, reason)
        self._release_target()
        self._handback_reason = reason
        if request_hold and was_engaged:
            self._hold("handback", then=then)
        else:
            self.engaged = False
            self._after_handback(f"handed back to PX4 ({reason})")

    def _after_handback(self, reason: str) -> None:
        self.command_source.reset()
        if self.profile.safety.exit_when_done:
            self._transition(S.DONE, reason)
            self._do(Finish(reason))
        else:
            self._transition(S.WAITING_FOR_TARGET, reason)
