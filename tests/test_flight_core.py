"""The flight core alone: every state and every fault input, as plain calls (no asyncio, no threads,
no clock: time is the ``now`` argument).  What a driver would send or ask PX4 is read off the
actions the core returns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.app import core as C
from companion.app.core import FlightCore, TickInputs
from companion.app.state import FlightState as S
from companion.config import load_profile
from companion.io.prompt import BoxPrompt, PointPrompt, Release
from companion.messages import AttitudeThrust, ImuSample, LinkStatus, TargetEstimate, TrackState

PROF = load_profile("indoor").with_overrides({"controller.hover_thrust_01": 0.5})  # no PX4 to read it from
DT = 0.01


class Source:
    """A command source: level at 0.5 thrust, or whatever ``out`` says (raise / NaN)."""

    def __init__(self):
        self.resets = 0
        self.out = "ok"
        self.calls = 0

    def reset(self):
        self.resets += 1

    def step(self, est, imu, t):
        self.calls += 1
        if self.out == "raise":
            raise RuntimeError("boom")
        thrust = math.nan if self.out == "nan" else 0.5
        return AttitudeThrust(t, np.array([1.0, 0, 0, 0]), thrust, "test")


def imu(t, finite=True):
    g = np.zeros(3) if finite else np.array([math.nan, 0, 0])
    return ImuSample(t, g, np.array([1.0, 0, 0, 0]))


def est(t, state=TrackState.TRACKING):
    return TargetEstimate(t, state, np.array([100.0, 100, 20, 40]), np.zeros(2))


def link(mode="POSCTL", changed=-math.inf, connected=True, problem=None, armed=True):
    return LinkStatus(connected, problem, mode, changed, armed)


def kinds(step):
    return [type(a).__name__ for a in step.actions]


def of(step, cls):
    return [a for a in step.actions if isinstance(a, cls)]


class Flight:
    """A core plus a tiny world: what PX4's mode is and when it changed, the estimate state."""

    def __init__(self, profile=PROF, **over):
        self.prof = profile.with_overrides(over) if over else profile
        self.src = Source()
        self.core = FlightCore(self.prof, self.src)
        self.t = 0.0
        self.mode, self.changed = "POSCTL", -math.inf
        self.track = TrackState.TRACKING
        self.selected = True
        self.link_kw: dict = {}
        self.imu_ok = True
        self.imu_none = False
        self.frame_age = None
        self.core.event(0.0, C.LinkReady())

    def set_mode(self, mode):
        self.mode, self.changed = mode, self.t

    def tick(self, prompts=(), events=()):
        self.t = round(self.t + DT, 6)
        e = None if not self.selected else est(self.t, self.track)
        inp = TickInputs(imu=None if self.imu_none else imu(self.t, self.imu_ok),
                         link=link(self.mode, self.changed, **self.link_kw), estimate=e, selected=self.selected,
                         frame_age_s=self.frame_age, prompts=tuple(prompts), events=tuple(events))
        step = self.core.step(self.t, inp)
        if of(step, C.ReleaseTarget):
            self.selected = False
        return step

    def run(self, seconds):
        steps = [self.tick() for _ in range(int(round(seconds / DT)))]
        return steps

    def engage(self):
        """WAITING -> streaming -> OFFBOARD accepted -> OFFBOARD_TRACKING, PX4 in OFFBOARD."""
        s = self.tick()
        assert self.core.state == S.ARMED_STREAMING, kinds(s)
        steps = self.run(self.prof.safety.pre_offboard_stream_s + 0.05)
        assert sum(len(of(s, C.StartOffboard)) for s in steps) == 1
        s = self.tick(events=[C.OffboardResult(True, "SUCCESS", self.t)])
        assert self.core.state == S.OFFBOARD_TRACKING
        self.set_mode("OFFBOARD")
        self.tick()
        return s


# ------------------------------------------------------------------ start-up
def test_connecting_does_nothing_until_the_link_is_ready_or_fails():
    core = FlightCore(PROF, Source())
    s = core.step(0.01, TickInputs(imu(0.01), link(), est(0.01), True))
    assert core.state == S.CONNECTING and not s.actions
    s = core.event(0.02, C.LinkReady())
    assert core.state == S.WAITING_FOR_TARGET and of(s, C.Transition)[0].new == S.WAITING_FOR_TARGET
    core2 = FlightCore(PROF, Source())
    core2.event(0.0, C.LinkFailed("link error: no autopilot"))
    assert core2.state == S.DONE and core2.last_reason == "link error: no autopilot"


def test_waiting_streams_hover_once_a_target_tracks():
    f = Flight()
    f.selected = False
    s = f.tick()
    assert f.core.state == S.WAITING_FOR_TARGET and not s.actions
    f.selected, f.track = True, TrackState.COASTING
    assert not f.tick().actions  # only a TRACKING target starts a flight
    f.track = TrackState.TRACKING
    s = f.tick()
    assert kinds(s) == ["EnableCommanding", "Transition", "Send"]
    assert s.actions[2].command.source == "pre-offboard hover" and f.core.state == S.ARMED_STREAMING


@pytest.mark.parametrize("fault", ["heartbeat", "stale", "nonfinite"])
def test_waiting_does_not_start_on_a_bad_link(fault):
    f = Flight()
    if fault == "heartbeat":
        f.link_kw = {"connected": False}
    elif fault == "stale":
        f.link_kw = {"problem": "attitude telemetry stale"}
    else:
        f.imu_ok = False
    assert not f.tick().actions and f.core.state == S.WAITING_FOR_TARGET
    assert f.core.counters.link_losses == f.core.counters.telemetry_stale == 0  # waiting does not count


def test_arming_first_and_a_refused_arm_releases_the_target():
    f = Flight(**{"safety.arm": True})
    f.link_kw = {"armed": False}
    s = f.tick()
    assert of(s, C.Arm) and f.core.state == S.WAITING_FOR_TARGET
    assert not of(f.tick(), C.Arm)  # asked once while the answer is pending
    s = f.tick(events=[C.ArmResult(False, "DENIED")])
    assert of(s, C.ReleaseTarget) and f.core.counters.arm_failures == 1
    f.selected, f.link_kw = True, {"armed": True}
    f.tick(events=[])
    assert f.core.state == S.ARMED_STREAMING


# ------------------------------------------------------------------ streaming and OFFBOARD
def test_offboard_is_requested_once_after_the_pre_stream():
    f = Flight()
    f.tick()
    t0 = f.t
    steps = f.run(3.0)
    starts = [s for s in steps if of(s, C.StartOffboard)]
    assert len(starts) == 1 and f.core.counters.offboard_requests == 1
    assert all(of(s, C.Send) for s in steps)  # hover streams all along
    i = steps.index(starts[0])
    assert t0 + (i + 1) * DT >= PROF.safety.pre_offboard_stream_s - 1e-9


def test_offboard_accepted_engages_the_command_source():
    f = Flight()
    f.engage()
    calls = f.src.calls
    s = f.tick()
    assert f.core.engaged and f.src.calls == calls + 1 and of(s, C.Send)[0].command.source == "test"


def test_offboard_refused_is_reported_never_retried():
    f = Flight()
    f.tick()
    f.run(PROF.safety.pre_offboard_stream_s + 0.05)
    s = f.tick(events=[C.OffboardResult(False, "COMMAND_DENIED", f.t)])
    assert f.core.state == S.WAITING_FOR_TARGET and "refused" in f.core.last_reason
    assert of(s, C.DisableCommanding) and of(s, C.ReleaseTarget) and f.core.counters.offboard_refused == 1
    assert not any(of(x, C.StartOffboard) or of(x, C.Send) for x in f.run(2.0))  # target released: nothing


@pytest.mark.parametrize("state", [TrackState.LOST, TrackState.IDLE])
def test_target_gone_before_offboard_stops_streaming(state):
    f = Flight()
    f.tick()
    f.run(PROF.safety.pre_offboard_stream_s + 0.05)  # a start is pending
    f.track = state
    s = f.tick()
    assert f.core.state == S.WAITING_FOR_TARGET and of(s, C.DisableCommanding) and of(s, C.CancelStart)
    s = f.tick(events=[C.OffboardResult(True, "SUCCESS", f.t)])  # granted after we gave up
    assert [a.purpose for a in of(s, C.StopOffboard)] == ["cleanup"] and f.core.state == S.WAITING_FOR_TARGET
    s = f.tick(events=[C.HoldResult(True, "SUCCESS", "cleanup")])
    assert f.core.state == S.WAITING_FOR_TARGET and not f.core.engaged


def test_pilot_policy_never_requests_and_engages_on_the_switch():
    f = Flight(**{"safety.offboard_request": "pilot"})
    f.tick()
    assert not any(of(s, C.StartOffboard) for s in f.run(3.0))
    f.set_mode("OFFBOARD")
    f.tick()
    assert f.core.state == S.OFFBOARD_TRACKING and f.core.engaged


# ------------------------------------------------------------------ engaged: coasting, lost, hand-back
@pytest.mark.parametrize("exit_when_done", [False, True])
def test_coast_reacquire_lose_level_out_and_hand_back(exit_when_done):
    f = Flight(**{"safety.exit_when_done": exit_when_done})
    f.engage()
    f.track = TrackState.COASTING
    f.tick()
    assert f.core.state == S.COASTING
    f.track = TrackState.TRACKING
    f.tick()
    assert f.core.state == S.OFFBOARD_TRACKING
    f.track = TrackState.LOST
    s = f.tick()
    assert f.core.state == S.LOST and of(s, C.Send)[0].command.source == "level-out"
    steps = f.run(PROF.safety.level_out_s + 0.05)
    hold = [s for s in steps if of(s, C.StopOffboard)]
    assert len(hold) == 1 and of(hold[0], C.DisableCommanding) and f.core.state == S.HANDING_BACK
    assert all(a.command.source == "level-out" for s in steps[:steps.index(hold[0])] for a in of(s, C.Send))
    assert not any(of(s, C.Send) for s in steps[steps.index(hold[0]):])
    s = f.tick(events=[C.HoldResult(True, "SUCCESS", "handback")])
    want = S.DONE if exit_when_done else S.WAITING_FOR_TARGET
    assert f.core.state == want and not f.core.engaged and f.core.counters.handbacks == 1
    assert bool(of(s, C.Finish)) == exit_when_done


def test_camera_loss_is_a_lost_target():
    f = Flight()
    f.engage()
    f.frame_age = PROF.tracker.coast_timeout_s + 0.1  # the tracker still says tracking
    f.tick()
    assert f.core.state == S.LOST


FAULTS = {
    "heartbeat lost": (lambda f: f.link_kw.update(connected=False), "link_losses"),
    "stale telemetry": (lambda f: f.link_kw.update(problem="attitude telemetry stale (300 ms > 200 ms)"), "telemetry_stale"),
    "non-finite telemetry": (lambda f: setattr(f, "imu_ok", False), "telemetry_stale"),
    "no telemetry": (lambda f: setattr(f, "imu_none", True), None),
    "source raises": (lambda f: setattr(f.src, "out", "raise"), "rejected_commands"),
    "source returns NaN": (lambda f: setattr(f.src, "out", "nan"), "rejected_commands"),
}


# the command source flies in OFFBOARD_TRACKING / COASTING; streaming and the level-out fly hover holds
COMBOS = [(st, fa) for st in ("ARMED_STREAMING", "OFFBOARD_TRACKING", "COASTING", "LOST") for fa in sorted(FAULTS)
          if not (fa.startswith("source") and st in ("ARMED_STREAMING", "LOST"))]


@pytest.mark.parametrize("state,fault", COMBOS)
def test_every_fault_in_every_commanding_state_stops_sending_and_hands_back(state, fault):
    f = Flight()
    if state == "ARMED_STREAMING":
        f.tick()
    else:
        f.engage()
        if state != "OFFBOARD_TRACKING":
            f.track = TrackState.COASTING if state == "COASTING" else TrackState.LOST
            f.tick()
    assert f.core.state.value == state
    engaged = f.core.engaged
    make, counter = FAULTS[fault]
    make(f)
    s = f.tick()
    acts = kinds(s)
    assert "DisableCommanding" in acts and "Send" not in acts, acts
    assert f.core.state in (S.HANDING_BACK, S.WAITING_FOR_TARGET), f.core.state
    assert of(s, C.ReleaseTarget)
    assert bool(of(s, C.StopOffboard)) == engaged  # HOLD only when OFFBOARD is ours
    if counter:
        assert getattr(f.core.counters, counter) >= 1
    if engaged:
        f.tick(events=[C.HoldResult(True, "SUCCESS", "handback")])
    assert f.core.state == S.WAITING_FOR_TARGET and not f.core.engaged


@pytest.mark.parametrize("event", ["watchdog", "rejected", "fault", "release"])
def test_driver_events_and_the_operator_hand_back(event):
    f = Flight()
    f.engage()
    ev = {"watchdog": C.WatchdogTrip("watchdog: no fresh command for 150 ms"),
          "rejected": C.CommandRejected("command 120 ms old"), "fault": C.Fault("internal error")}.get(event)
    s = f.tick(events=[ev] if ev else [], prompts=[Release()] if event == "release" else [])
    assert of(s, C.DisableCommanding) and not of(s, C.Send) and f.core.state != S.OFFBOARD_TRACKING
    if event == "watchdog":  # the watchdog asked for HOLD itself: no second request, done at once
        assert not of(s, C.StopOffboard) and f.core.state == S.WAITING_FOR_TARGET
        assert f.core.counters.watchdog_trips == 1 and not f.core.engaged
    else:
        assert [a.purpose for a in of(s, C.StopOffboard)] == ["handback"] and f.core.state == S.HANDING_BACK
        assert f.core.counters.rejected_commands == (1 if event == "rejected" else 0)
    # the same step never starts another flight, though the inputs still said "tracking"
    assert not of(s, C.EnableCommanding)


def test_a_failed_hold_is_counted_and_no_setpoint_follows():
    f = Flight()
    f.engage()
    f.link_kw = {"problem": "attitude telemetry stale"}
    f.tick()
    f.link_kw = {}
    s = f.tick(events=[C.HoldResult(False, "no answer within 3 s", "handback")])
    assert f.core.counters.handback_failures == 1 and f.core.state == S.WAITING_FOR_TARGET
    assert not of(s, C.Send) and not of(s, C.EnableCommanding)


def test_pilot_leaving_offboard_yields_without_a_mode_request():
    f = Flight()
    f.engage()
    f.set_mode("POSCTL")
    s = f.tick()
    assert f.core.state == S.WAITING_FOR_TARGET and f.core.counters.pilot_takeovers == 1
    assert of(s, C.DisableCommanding) and of(s, C.ReleaseTarget) and not of(s, C.StopOffboard)
    assert not any(of(x, C.StartOffboard) or of(x, C.Send) for x in f.run(2.0))


def test_a_mode_change_we_never_saw_as_offboard_is_the_pilot_too():
    f = Flight()
    f.tick()
    f.run(PROF.safety.pre_offboard_stream_s + 0.05)
    f.tick(events=[C.OffboardResult(True, "SUCCESS", f.t)])
    f.set_mode("ALTCTL")  # PX4 went OFFBOARD and out again between two polls
    f.tick()
    assert f.core.state == S.WAITING_FOR_TARGET and f.core.counters.pilot_takeovers == 1


def test_offboard_never_reported_after_the_start_yields():
    f = Flight()
    f.tick()
    f.run(PROF.safety.pre_offboard_stream_s + 0.05)
    f.tick(events=[C.OffboardResult(True, "SUCCESS", f.t)])
    steps = f.run(C.OFFBOARD_CONFIRM_S + 0.1)
    assert f.core.state == S.WAITING_FOR_TARGET and "never reported OFFBOARD" in f.core.last_reason
    assert not any(of(s, C.StopOffboard) for s in steps)


# ------------------------------------------------------------------ prompts
def test_prompts_select_release_or_are_ignored_while_handing_back():
    f = Flight()
    f.selected = False
    s = f.tick(prompts=[PointPrompt(10.0, 20.0), BoxPrompt((1.0, 2.0, 3.0, 4.0))])
    assert [type(a.prompt).__name__ for a in of(s, C.SelectTarget)] == ["PointPrompt", "BoxPrompt"]
    s = f.tick(prompts=[Release()])
    assert of(s, C.ReleaseTarget) and f.core.state == S.WAITING_FOR_TARGET
    f.selected = True
    f.engage()
    f.link_kw = {"connected": False}
    f.tick()
    assert f.core.state == S.HANDING_BACK
    s = f.tick(prompts=[PointPrompt(1.0, 1.0)])
    assert not of(s, C.SelectTarget) and f.core.counters.prompts == 4


# ------------------------------------------------------------------ the way out
def test_shutdown_while_engaged_hands_back_then_done():
    f = Flight()
    f.engage()
    s = f.core.shutdown(f.t, "SIGTERM")
    assert kinds(s)[0] == "DisableCommanding" and f.core.state == S.HANDING_BACK
    (hold,) = of(s, C.StopOffboard)
    assert hold.purpose == "shutdown" and hold.timeout_s == C.SHUTDOWN_HOLD_TIMEOUT_S
    f.core.event(f.t, C.HoldResult(False, "link closed", "shutdown"))
    assert f.core.counters.handback_failures == 1 and not f.core.engaged and f.core.state == S.HANDING_BACK
    f.core.finish("SIGTERM")
    assert f.core.state == S.DONE


def test_shutdown_during_an_unanswered_handback_asks_no_second_hold():
    f = Flight()
    f.engage()
    f.link_kw = {"connected": False}
    s = f.tick()
    assert f.core.state == S.HANDING_BACK and [h.purpose for h in of(s, C.StopOffboard)] == ["handback"]
    s = f.core.shutdown(f.t, "SIGTERM")  # the hand-back's answer never came (a dead link)
    assert kinds(s) == ["DisableCommanding"] and f.core.state == S.HANDING_BACK
    f.core.finish("SIGTERM")
    assert f.core.state == S.DONE


def test_shutdown_when_not_engaged_asks_nothing():
    f = Flight()
    f.tick()  # streaming, not engaged
    s = f.core.shutdown(f.t, "SIGINT")
    assert kinds(s) == ["DisableCommanding"] and f.core.state == S.ARMED_STREAMING
    f.core.finish("SIGINT")
    assert f.core.state == S.DONE


def test_the_core_is_deterministic():
    def fly():
        f = Flight()
        f.engage()
        f.track = TrackState.LOST
        out = [kinds(s) for s in f.run(PROF.safety.level_out_s + 0.2)]
        return out, f.core.counters.as_dict(), f.core.state
    assert fly() == fly()


# ------------------------------------------------------------------ the target-loss policy
@pytest.mark.parametrize("seq,then,level_out", [
    (["hold", "handback"], "HOLD", True), (["handback"], "HOLD", False), (["hold", "land"], "LAND", True),
    (["land"], "LAND", False), (["hold", "rtl"], "RTL", True), (["rtl"], "RTL", False),
])
def test_target_loss_follows_the_configured_sequence(seq, then, level_out):
    f = Flight(**{"safety.target_lost_sequence": seq})
    f.engage()
    f.track = TrackState.LOST
    s = f.tick()
    assert f.core.state in (S.LOST, S.HANDING_BACK)
    steps = [s] + f.run(PROF.safety.level_out_s + 0.05)
    stops = [a for st in steps for a in of(st, C.StopOffboard)]
    assert len(stops) == 1 and stops[0].then == then and stops[0].purpose == "handback"
    first = next(i for i, st in enumerate(steps) if of(st, C.StopOffboard))
    sent = [a for st in steps[:first + 1] for a in of(st, C.Send)]
    if level_out:  # level at hover for level_out_s, then out of OFFBOARD
        assert first * DT == pytest.approx(PROF.safety.level_out_s, abs=2 * DT)
        assert sent and all(a.command.source == "level-out" for a in sent)
    else:  # straight out
        assert first == 0 and not sent
    assert not any(of(st, C.Send) for st in steps[first + 1:])  # never a setpoint after it
    f.tick(events=[C.HoldResult(True, "SUCCESS", "handback")])
    assert f.core.state == S.WAITING_FOR_TARGET and not f.core.engaged


@pytest.mark.parametrize("then", ["land", "rtl"])
def test_a_refused_land_or_rtl_still_leaves_offboard_to_hold(then):
    f = Flight(**{"safety.target_lost_sequence": [then]})
    f.engage()
    f.track = TrackState.LOST
    s = f.tick()
    assert of(s, C.StopOffboard)[0].then == then.upper()
    s = f.tick(events=[C.HoldResult(False, "DENIED", "handback")])
    assert [a.then for a in of(s, C.StopOffboard)] == ["HOLD"] and f.core.state == S.HANDING_BACK
    assert f.core.counters.handback_failures == 1
    f.tick(events=[C.HoldResult(True, "SUCCESS", "handback")])
    assert f.core.state == S.WAITING_FOR_TARGET and not f.core.engaged


def test_coasting_ends_in_the_loss_policy_never_an_endless_hover():
    """The tracker coasts, then reports LOST: OFFBOARD always ends, whatever the sequence."""
    for seq in (["hold", "handback"], ["land"]):
        f = Flight(**{"safety.target_lost_sequence": seq})
        f.engage()
        f.track = TrackState.COASTING
        f.run(1.0)
        assert f.core.state == S.COASTING
        f.track = TrackState.LOST
        steps = f.run(PROF.safety.level_out_s + 0.1)
        assert any(of(st, C.StopOffboard) for st in steps) and f.core.state == S.HANDING_BACK


def test_a_target_reacquired_during_the_level_out_is_flown_on():
    """LOST levels out; the tracker finding the target again inside level_out_s resumes tracking
    (no hand-back); losing it again restarts the whole level-out."""
    f = Flight()
    f.engage()
    f.track = TrackState.LOST
    f.tick()
    steps = f.run(0.5 * PROF.safety.level_out_s)
    assert f.core.state == S.LOST and all(a.command.source == "level-out" for s in steps for a in of(s, C.Send))
    f.track = TrackState.TRACKING
    s = f.tick()
    assert f.core.state == S.OFFBOARD_TRACKING and not of(s, C.StopOffboard)
    assert [a.command.source for a in of(s, C.Send)] == ["test"] and f.core.counters.reacquired_in_level_out == 1
    f.track = TrackState.LOST
    steps = [f.tick()] + f.run(PROF.safety.level_out_s + 0.05)
    first = next(i for i, st in enumerate(steps) if of(st, C.StopOffboard))
    assert first * DT == pytest.approx(PROF.safety.level_out_s, abs=2 * DT) and f.core.state == S.HANDING_BACK
