"""The real App (real MAVSDK) against the mock PX4 in another process, over UDP on 127.0.0.1.

Everything is asserted on what the mock RECEIVED (its log); the clock is time.monotonic(),
shared by both processes.  Bounds are the issue's; no test sleeps longer than it must.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion.app import App
from companion.config import load_profile
from companion.control.hover import HoverHold
from companion.io.prompt import PointPrompt
from px4mock import REPO, MockPx4Process, deployed_priority, free_udp_port

pytestmark = pytest.mark.timeout(90)


def _profile(port: int, **over):
    base = {"link.connect_url": f"udpin://127.0.0.1:{port}", "link.autopilot_timeout_s": 10.0,
            "safety.pre_offboard_stream_s": 1.2}
    base.update(over)
    return load_profile("indoor").with_overrides(base)


async def _until(pred, timeout_s: float, what: str, poll_s: float = 0.02, why=None):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        await asyncio.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}" + (f" ({why()})" if why else ""))


class Harness:
    """App task + mock process, started client-first (MAVSDK binds before the mock sends)."""

    def __init__(self, tmp_path, command_source=None, mock_args=(), shipped_watchdog=False, **over):
        self.port = free_udp_port()
        if not shipped_watchdog:
            # Tests of OTHER behaviours must not fail on a host that steals the CPU for > 100 ms
            # (measured here at load 9-12 on 2 shared cores: 200 ms telemetry gaps too); the
            # stream and watchdog tests keep the shipped limits.
            over.setdefault("safety.command_max_age_s", 0.5)
            over.setdefault("link.telemetry_stale_s", 0.5)
        self.profile = _profile(self.port, **over)
        self.source = command_source or HoverHold(self.profile.controller)
        self.app = App(self.profile, command_source=self.source, handle_signals=False)
        self.log = tmp_path / "mock.jsonl"
        self.mock_args = mock_args
        self.mock = None
        self.task = None

    async def __aenter__(self):
        self._prio = deployed_priority()
        self._prio.__enter__()  # before MAVSDK's threads exist, so they inherit it
        self.task = asyncio.ensure_future(self.app.run())
        await asyncio.sleep(0.2)
        self.mock = MockPx4Process(self.port, self.log, *self.mock_args)
        await _until(lambda: self.app.state.value == "WAITING_FOR_TARGET", 15.0, "the app to connect")
        return self

    def why(self) -> str:
        a = self.app
        return (f"state {a.state.value}: {a.last_reason}; mode {a.link.flight_mode}; counters {a.snapshot().counters}; "
                f"mock {[r for r in self.mock.records() if r['kind'] in ('mode', 'command') and r.get('command') != 512]}")

    async def engage(self):
        self.app.inbox.put(PointPrompt(100.0, 100.0))
        await _until(lambda: self.app.state.value == "OFFBOARD_TRACKING", 10.0, "OFFBOARD_TRACKING", why=self.why)
        await _until(lambda: self.app.link.flight_mode == "OFFBOARD", 3.0, "PX4 to report OFFBOARD")

    async def __aexit__(self, *exc):
        if self.task is not None and not self.task.done():
            self.app.request_stop("test end")
            try:
                self.rc = await asyncio.wait_for(self.task, 5.0)
            finally:
                pass
        if self.mock is not None:
            self.mock.stop()
        self._prio.__exit__(None, None, None)


def _check_setpoints(sps, prof):
    c = prof.controller
    for r in sps:
        assert math.isfinite(r["thrust"]) and c.thrust_min_01 - 1e-6 <= r["thrust"] <= c.thrust_max_01 + 1e-6, r
        q = np.asarray(r["q"])
        assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-3, r
        assert r["type_mask"] == 7  # attitude + thrust, body rates ignored


@pytest.mark.slow
async def test_streams_before_offboard_rate_and_gaps(tmp_path):
    async with Harness(tmp_path, shipped_watchdog=True) as h:
        await h.engage()
        t0 = time.monotonic()
        await asyncio.sleep(10.0)
        t1 = time.monotonic()
        recs = h.mock.records()
        assert h.app.state.value == "OFFBOARD_TRACKING", h.app.last_reason
    sps = [r for r in recs if r["kind"] == "setpoint"]
    reqs = [r for r in recs if r["kind"] == "command" and r["command"] == 176 and r["mode_requested"] == "OFFBOARD"]
    assert len(reqs) == 1 and reqs[0]["result"] == 0
    # no OFFBOARD request before setpoints stream (> pre_offboard_stream_s of them)
    first_sp = sps[0]["t_s"]
    assert reqs[0]["t_s"] - first_sp >= h.profile.safety.pre_offboard_stream_s - 0.05
    before = [r for r in sps if r["t_s"] < reqs[0]["t_s"]]
    assert len(before) >= 90 * h.profile.safety.pre_offboard_stream_s
    win = np.array([r["t_s"] for r in sps if t0 <= r["t_s"] <= t1])
    gaps = np.diff(win)
    rate = 1.0 / np.median(gaps)
    print(f"10 s window: {len(win)} setpoints, median rate {rate:.1f} Hz, max gap {gaps.max() * 1e3:.1f} ms, "
          f"p99 gap {np.percentile(gaps, 99) * 1e3:.1f} ms")
    assert rate >= 95.0
    assert gaps.max() <= 0.050
    assert win[0] - t0 < 0.05 and t1 - win[-1] < 0.05
    _check_setpoints(sps, h.profile)
    # request_stop while engaged: HOLD requested, run() returned 0
    assert h.rc == 0
    holds = [r for r in recs + h.mock.records() if r["kind"] == "command" and r.get("mode_requested") == "HOLD"]
    assert holds


async def test_offboard_refused_is_reported_and_safe(tmp_path):
    async with Harness(tmp_path) as h:
        h.mock.control(cmd="refuse_offboard", on=True)
        states = []
        h.app.add_observer(type("O", (), {"on_state": lambda self, o, n, r, t: states.append((o, n, r))})())
        n0, t0 = h.app.link.attitude_q.count, time.monotonic()
        h.app.inbox.put(PointPrompt(10.0, 10.0))
        await _until(lambda: h.app.counters.offboard_refused == 1, 10.0, "the refusal", why=h.why)
        # the link raised the attitude stream to link.telemetry_rate_hz (MAV_CMD 511 honoured)
        att_hz = (h.app.link.attitude_q.count - n0) / (time.monotonic() - t0)
        assert att_hz >= 0.6 * h.profile.link.telemetry_rate_hz, att_hz
        assert h.app.state.value == "WAITING_FOR_TARGET"
        assert any("refused" in r and n == "WAITING_FOR_TARGET" for o, n, r in states), states
        sent = h.app.link.sent
        assert not h.app.link.commanding
        await asyncio.sleep(1.5)  # never retries by itself, never sends again
        assert h.app.link.sent == sent
        st = h.mock.control(cmd="state")
        assert st["mode"] == "POSCTL"
        reqs = h.mock.mode_requests("OFFBOARD")
        assert len(reqs) == 1 and reqs[0]["result"] != 0
        assert not h.mock.mode_requests("HOLD")  # the pilot's mode is left alone
        assert not [m for m in h.mock.mode_changes() if m["to"] == "OFFBOARD"]
        _check_setpoints(h.mock.setpoints(), h.profile)


@pytest.mark.slow
async def test_heartbeat_loss_stops_commanding_and_hands_back(tmp_path):
    async with Harness(tmp_path) as h:
        await h.engage()
        t_off = time.monotonic()
        h.mock.control(cmd="heartbeat", on=False)
        await _until(lambda: h.app.counters.link_losses >= 1, 6.0, "the link loss")
        t_seen = time.monotonic()
        assert t_seen - t_off <= h.profile.link.heartbeat_lost_s + 1.0
        assert not h.app.link.commanding
        await _until(lambda: h.app.state.value == "WAITING_FOR_TARGET", 5.0, "the hand-back")
        await asyncio.sleep(0.5)
        recs = h.mock.records()
        holds = [r for r in recs if r["kind"] == "command" and r.get("mode_requested") == "HOLD" and r["t_s"] > t_off]
        assert holds and holds[0]["result"] == 0, "offboard stop -> HOLD must reach PX4"
        last_sp = max(r["t_s"] for r in recs if r["kind"] == "setpoint")
        assert last_sp <= holds[0]["t_s"] + 0.1, "setpoints kept flowing after the hand-back"
        assert h.mock.control(cmd="state")["mode"] == "HOLD"


class StallingSource:
    """An honest command source that, once armed, blocks the caller (the whole event loop) once."""

    def __init__(self, cfg, stall_s: float):
        self.inner = HoverHold(cfg)
        self.stall_s = stall_s
        self.armed = False
        self.stalled_at = None

    def reset(self):
        self.inner.reset()

    def set_hover_thrust(self, value_01):  # PX4's MPC_THR_HOVER, from the core at connect
        self.inner.set_hover_thrust(value_01)

    def step(self, estimate, imu, t_s):
        if self.armed and self.stalled_at is None:
            self.stalled_at = time.monotonic()
            time.sleep(self.stall_s)
        return self.inner.step(estimate, imu, t_s)


async def test_stalled_command_source_watchdog_hands_back(tmp_path):
    prof_probe = _profile(1)
    src = StallingSource(prof_probe.controller, stall_s=1.5)
    async with Harness(tmp_path, command_source=src, shipped_watchdog=True) as h:
        await h.engage()
        await asyncio.sleep(0.3)
        src.armed = True
        await _until(lambda: h.app.counters.watchdog_trips == 1, 5.0, "the watchdog trip")
        await _until(lambda: h.app.state.value == "WAITING_FOR_TARGET", 5.0, "the hand-back")
        sent = h.app.link.sent
        await asyncio.sleep(0.5)
        assert h.app.link.sent == sent, "the app kept commanding after its watchdog fired"
        recs = h.mock.records()
    limit = h.profile.safety.command_max_age_s
    holds = [r for r in recs if r["kind"] == "command" and r.get("mode_requested") == "HOLD"]
    assert holds and holds[0]["result"] == 0
    delay = holds[0]["t_s"] - src.stalled_at
    print(f"stall -> HOLD request at the autopilot: {delay * 1e3:.0f} ms (limit {limit * 1e3:.0f} ms)")
    assert delay <= limit + 0.05, delay  # the watchdog polls every 5 ms; 50 ms of slack for a busy host
    after = [r for r in recs if r["kind"] == "setpoint" and r["t_s"] > holds[0]["t_s"] + 0.05]
    assert not after, f"{len(after)} setpoints reached PX4 after the hand-back"


async def test_pilot_mode_switch_app_yields_and_never_reengages(tmp_path):
    async with Harness(tmp_path) as h:
        await h.engage()
        t_sw = time.monotonic()
        h.mock.control(cmd="pilot_mode", mode="POSCTL")
        await _until(lambda: h.app.counters.pilot_takeovers == 1, 3.0, "the app to notice the pilot",
                     why=lambda: f"state {h.app.state.value}: {h.app.last_reason}; mode {h.app.link.flight_mode}; "
                                 f"counters {h.app.snapshot().counters}")
        assert h.app.state.value == "WAITING_FOR_TARGET"
        assert not h.app.link.commanding
        await asyncio.sleep(2.0)
        reqs = [r for r in h.mock.mode_requests() if r["t_s"] > t_sw]
        assert not reqs, f"the app requested a mode after the pilot took over: {reqs}"
        assert h.mock.control(cmd="state")["mode"] == "POSCTL"


async def test_no_autopilot_is_a_clear_error_exit_2(tmp_path, caplog):
    port = free_udp_port()
    prof = _profile(port, **{"link.autopilot_timeout_s": 0.5})
    app = App(prof, command_source=HoverHold(prof.controller), handle_signals=False)
    t = time.monotonic()
    rc = await asyncio.wait_for(app.run(), 10.0)
    assert rc == 2 and time.monotonic() - t < 5.0
    assert "no autopilot heartbeat" in caplog.text


@pytest.mark.slow
@pytest.mark.parametrize("link_alive", [True, False], ids=["link-up", "link-dead"])
def test_sigterm_companion_run_holds_and_exits_0_within_2s(tmp_path, link_alive):
    port = free_udp_port()
    prof_file = tmp_path / "p.toml"
    prof_file.write_text('extends = "indoor"\nname = "sigterm-test"\n[safety]\npre_offboard_stream_s = 1.2\n')
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with deployed_priority():
        app = subprocess.Popen([sys.executable, "-m", "companion", "run", "--profile", str(prof_file),
                                "--connect", f"udpin://127.0.0.1:{port}", "--camera", "none", "--prompt", "100,100",
                                "--no-operator"],
                               cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    mock = None
    try:
        time.sleep(0.5)
        mock = MockPx4Process(port, tmp_path / "mock.jsonl")
        t_end = time.monotonic() + 20.0
        while time.monotonic() < t_end and mock.control(cmd="state")["mode"] != "OFFBOARD":
            assert app.poll() is None, app.stdout.read()
            time.sleep(0.05)
        assert mock.control(cmd="state")["mode"] == "OFFBOARD"
        if not link_alive:
            mock.control(cmd="link", on=False)
            time.sleep(0.3)  # the app notices the stale telemetry and starts a hand-back that cannot land
        t_sig = time.monotonic()
        app.send_signal(signal.SIGTERM)
        rc = app.wait(5.0)
        dt = time.monotonic() - t_sig
        out = app.stdout.read()
        assert rc == 0, out
        assert dt <= 2.0, f"exit took {dt:.2f} s"
        if not link_alive:  # nothing can reach PX4: its own offboard-loss failsafe must take over
            t_end = time.monotonic() + 5.0
            while time.monotonic() < t_end and not any(m["reason"] == "failsafe" for m in mock.mode_changes()):
                time.sleep(0.05)
            assert any(m["reason"] == "failsafe" for m in mock.mode_changes())
            print(f"SIGTERM on a dead link -> exit {dt * 1e3:.0f} ms")
            return
        holds = [r for r in mock.mode_requests("HOLD") if r["t_s"] >= t_sig]
        assert holds and holds[0]["result"] == 0, out
        assert mock.control(cmd="state")["mode"] == "HOLD"
        print(f"SIGTERM -> exit {dt * 1e3:.0f} ms, HOLD requested {(holds[0]['t_s'] - t_sig) * 1e3:.0f} ms after")
    finally:
        if app.poll() is None:
            app.kill()
            app.wait()
        app.stdout.close()
        if mock is not None:
            mock.stop()


@pytest.mark.slow
async def test_dead_link_stops_commanding_and_px4_failsafe_is_not_masked(tmp_path):
    async with Harness(tmp_path) as h:
        await h.engage()
        t_off = time.monotonic()
        h.mock.control(cmd="link", on=False)  # a dead radio: nothing either way
        await _until(lambda: not h.app.link.commanding, 2.0, "the app to stop commanding")
        t_stop = time.monotonic()
        assert t_stop - t_off <= h.profile.link.telemetry_stale_s + 0.3
        assert h.app.counters.telemetry_stale >= 1
        # PX4 sees no setpoint for COM_OF_LOSS_T and fails safe by itself
        await _until(lambda: any(m["reason"] == "failsafe" for m in h.mock.mode_changes()), 5.0, "PX4's failsafe")
        await _until(lambda: h.app.state.value == "WAITING_FOR_TARGET", 8.0, "the app to settle")
        h.mock.control(cmd="link", on=True)
        t_on = time.monotonic()
        await asyncio.sleep(1.0)
        late = [r for r in h.mock.setpoints() if r["t_s"] > t_on]
        assert not late, f"{len(late)} setpoints (MAVSDK re-sends?) after the link came back"
        assert h.mock.control(cmd="state")["mode"] == "HOLD"


async def test_pilot_policy_waits_for_the_pilot(tmp_path):
    async with Harness(tmp_path, **{"safety.offboard_request": "pilot"}) as h:
        h.app.inbox.put(PointPrompt(10.0, 10.0))
        await _until(lambda: h.app.state.value == "ARMED_STREAMING", 5.0, "streaming")
        await asyncio.sleep(h.profile.safety.pre_offboard_stream_s + 0.5)
        assert h.app.state.value == "ARMED_STREAMING" and not h.mock.mode_requests()
        h.mock.control(cmd="pilot_mode", mode="OFFBOARD")
        await _until(lambda: h.app.state.value == "OFFBOARD_TRACKING", 3.0, "the app to engage")
        await asyncio.sleep(0.3)
        assert h.mock.control(cmd="state")["mode"] == "OFFBOARD"
        assert not h.mock.mode_requests()  # the app itself never asked for a mode


async def test_arm_first_on_the_ground(tmp_path):
    async with Harness(tmp_path, mock_args=("--on-ground",), **{"safety.arm": True}) as h:
        assert not h.app.link.armed
        await h.engage()
        recs = h.mock.records()
        arm = [r for r in recs if r["kind"] == "command" and r["command"] == 400]
        off = h.mock.mode_requests("OFFBOARD")
        assert arm and arm[0]["result"] == 0 and arm[0]["params"][0] == 1.0
        assert arm[0]["t_s"] < off[0]["t_s"] and h.app.link.armed


@pytest.mark.parametrize("then,cmd_id", [("LAND", 21), ("RTL", 20)])
async def test_loss_policy_land_and_rtl_reach_px4_through_mavsdk(tmp_path, then, cmd_id):
    """The target-loss policy's way out (safety.target_lost_sequence "land" / "rtl"): the link stops
    sending, then MAVSDK's action land / return_to_launch reaches the mock, which leaves OFFBOARD."""
    async with Harness(tmp_path) as h:
        await h.engage()
        res = await h.app.link.stop_offboard(then=then)
        t_cmd = time.monotonic()
        assert res.ok, res.reason
        await _until(lambda: h.mock.control(cmd="state")["mode"] in ({then, "LAND"}), 3.0, f"PX4 in {then}")
        reqs = [r for r in h.mock.records() if r["kind"] == "command" and r.get("mode_requested") == then]
        assert reqs and reqs[0]["result"] == 0 and reqs[0]["command"] in (cmd_id, 176), reqs
        await asyncio.sleep(0.3)
        assert not [r for r in h.mock.setpoints() if r["t_s"] > t_cmd + 0.05]  # nothing sent after it
        await _until(lambda: h.app.state.value == "WAITING_FOR_TARGET", 3.0, "the app to yield")
