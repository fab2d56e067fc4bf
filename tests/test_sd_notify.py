"""Issue 10, item 2: systemd's notify protocol.  A Unix datagram socket stands in for systemd
(``NOTIFY_SOCKET``); the product (``companion run``) flies against the mock PX4 process and the
messages must come in order: nothing before the link is up, then READY=1, a STATUS= line per flight
state, WATCHDOG=1 keep-alives while the loop runs, STOPPING=1 on SIGTERM, the last STATUS=DONE."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from companion.app import App, service
from companion.config import load_profile
from companion.control.hover import HoverHold
from companion.io.prompt import PointPrompt
from companion.io.sd_notify import SdNotifier
from px4mock import REPO, MockPx4Process, deployed_priority, free_udp_port


class FakeSystemd:
    """The service manager's end of NOTIFY_SOCKET: every datagram with its arrival time (a reader
    thread, so arrivals are timed even while the caller's own loop is blocked)."""

    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self._got: list[tuple[float, list[str]]] = []
        self.got: list[tuple[float, list[str]]] = []
        self._lock = threading.Lock()
        self._run = True
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while self._run:
            try:
                data = self.sock.recv(65536)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError:
                return
            with self._lock:
                self._got.append((time.monotonic(), data.decode().split("\n")))

    def poll(self) -> None:
        time.sleep(0.02)
        with self._lock:
            self.got = list(self._got)

    def lines(self) -> list[str]:
        return [line for _, msg in self.got for line in msg]

    def statuses(self) -> list[str]:
        return [line.split("=", 1)[1].split(":", 1)[0] for line in self.lines() if line.startswith("STATUS=")]

    def close(self) -> None:
        self._run = False
        self._thread.join(2.0)
        self.sock.close()


def test_decisions():
    assert service.on_transition("CONNECTING", "WAITING_FOR_TARGET", "autopilot connected") == \
        ["READY=1", "STATUS=WAITING_FOR_TARGET: autopilot connected"]
    assert service.on_transition("CONNECTING", "DONE", "stopped while connecting") == \
        ["STATUS=DONE: stopped while connecting"]  # never ready
    assert service.on_stop("SIGTERM")[0] == "STOPPING=1"
    assert not service.keepalive_due(10.0, 0.0, None, 10.0)  # no systemd watchdog
    assert service.keepalive_due(10.0, 9.4, 1.0, 9.99)
    assert not service.keepalive_due(10.0, 9.6, 1.0, 9.99)  # not yet half the interval
    assert not service.keepalive_due(10.0, 9.4, 1.0, 9.0)  # the loop has not ticked for 1 s
    assert not service.keepalive_due(10.0, 9.4, 1.0, 9.99, stopping=True)


def test_notifier_env_and_abstract_socket(tmp_path):
    assert not SdNotifier({}).enabled and not SdNotifier({}).send("READY=1")
    n = SdNotifier({"NOTIFY_SOCKET": "@companion-test-%d" % os.getpid(), "WATCHDOG_USEC": "3000000"})
    assert n.address.startswith("\0") and n.watchdog_s == 3.0
    assert SdNotifier({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}).watchdog_s is None  # not ours
    fake = FakeSystemd(tmp_path / "n.sock")
    n = SdNotifier({"NOTIFY_SOCKET": fake.path})
    assert n.send("STATUS=a\nb", "X=1")
    fake.poll()
    assert fake.got[0][1] == ["STATUS=a b", "X=1"]  # one datagram, a line never split
    fake.close()
    assert not n.send("READY=1")  # the manager went away: False, logged once, no exception
    n.close()


@pytest.mark.slow
def test_companion_run_notifies_systemd_in_order(tmp_path):
    fake = FakeSystemd(tmp_path / "notify.sock")
    port = free_udp_port()
    prof = tmp_path / "p.toml"
    prof.write_text('extends = "indoor"\nname = "notify-test"\n[link]\ntelemetry_stale_s = 0.6\n'
                    "[safety]\npre_offboard_stream_s = 1.2\ncommand_max_age_s = 0.5\n")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               NOTIFY_SOCKET=fake.path, WATCHDOG_USEC="400000")
    with deployed_priority():
        app = subprocess.Popen([sys.executable, "-m", "companion", "run", "--profile", str(prof), "--no-operator",
                                "--connect", f"udpin://127.0.0.1:{port}", "--camera", "none", "--prompt", "100,100"],
                               cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    mock = None
    try:
        time.sleep(1.0)
        fake.poll()
        assert fake.got == [], "nothing may be sent before the autopilot link is up"
        mock = MockPx4Process(port, tmp_path / "mock.jsonl")
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and "OFFBOARD_TRACKING" not in fake.statuses():
            assert app.poll() is None, app.stderr.read()
            fake.poll()
        assert "OFFBOARD_TRACKING" in fake.statuses(), fake.lines()
        t_engaged = time.monotonic()
        while time.monotonic() < t_engaged + 1.0:
            fake.poll()
        app.send_signal(signal.SIGTERM)
        assert app.wait(10.0) == 0
        fake.poll()
    finally:
        if app.poll() is None:
            app.kill()
            app.wait()
        err = app.stderr.read()
        app.stderr.close()
        if mock is not None:
            mock.stop()
        fake.close()
    lines = fake.lines()
    assert lines[0] == "READY=1" and lines[1].startswith("STATUS=WAITING_FOR_TARGET"), lines
    assert fake.statuses() == ["WAITING_FOR_TARGET", "ARMED_STREAMING", "OFFBOARD_TRACKING", "stopping",
                               "HANDING_BACK", "DONE"], lines
    stop = lines.index("STOPPING=1")
    assert lines.count("READY=1") == 1 and lines.count("STOPPING=1") == 1
    assert lines[-1].startswith("STATUS=DONE"), lines
    dogs = [t for t, msg in fake.got if msg == ["WATCHDOG=1"]]
    # every 0.2 s while flying (the interval's half), none after the stop began
    assert len(dogs) >= 4, (lines, err[-2000:])
    assert "WATCHDOG=1" not in lines[stop:], lines
    gaps = [b - a for a, b in zip(dogs, dogs[1:])]
    assert min(gaps) >= 0.15, gaps  # never faster than half the interval (minus this reader's jitter)


async def test_no_keepalive_while_the_control_loop_hangs(tmp_path):
    """A command source that blocks the loop for 1.2 s: the keep-alives stop for as long (and the
    command watchdog hands back); they resume when the loop ticks again."""
    fake = FakeSystemd(tmp_path / "n.sock")
    port = free_udp_port()
    prof = load_profile("indoor").with_overrides({"link.connect_url": f"udpin://127.0.0.1:{port}",
                                                  "safety.pre_offboard_stream_s": 1.2,
                                                  "safety.command_max_age_s": 0.5})

    class Hangs(HoverHold):
        hang_at: float | None = None
        hung_t: float = 0.0

        def step(self, est, imu, t_s):
            if self.hang_at is not None and t_s >= self.hang_at:
                self.hang_at, self.hung_t = None, time.monotonic()
                time.sleep(1.2)  # a bug: the loop's thread blocked
            return super().step(est, imu, t_s)

    src = Hangs(prof.controller)
    app = App(prof, command_source=src, handle_signals=False,
              notifier=SdNotifier({"NOTIFY_SOCKET": fake.path, "WATCHDOG_USEC": "200000"}))
    run = asyncio.ensure_future(app.run())
    mock = MockPx4Process(port, tmp_path / "mock.jsonl")
    app.inbox.put(PointPrompt(1.0, 1.0))  # no camera: a prompt selects "a target", HoverHold flies
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and app.state.value != "OFFBOARD_TRACKING":
            await asyncio.sleep(0.05)
        assert app.state.value == "OFFBOARD_TRACKING"
        src.hang_at = app.clock.now() + 0.5
        await asyncio.sleep(2.5)  # the hang blocks this coroutine too
        fake.poll()
        app.request_stop("test over")
        assert await asyncio.wait_for(run, 10.0) == 0
        fake.poll()
    finally:
        mock.stop()
        fake.close()
    t_hang = src.hung_t
    assert t_hang > 0
    dogs = [t for t, msg in fake.got if msg == ["WATCHDOG=1"]]
    rel = [round(t - t_hang, 2) for t in dogs]
    assert any(r < 0 for r in rel) and any(r > 1.2 for r in rel), rel  # before and after the hang
    # healthy for LOOP_MAX_GAP_S after the last tick, then silent until the loop ticks again
    assert not [r for r in rel if service.LOOP_MAX_GAP_S + 0.05 < r < 1.2], rel
    assert app.counters.watchdog_trips >= 1  # meanwhile the command watchdog handed back
