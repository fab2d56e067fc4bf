"""Test helper: the mock PX4 as a SUBPROCESS over UDP on 127.0.0.1 with fresh ports.

Tests assert on what the mock received (its JSON-lines log), never on monkeypatched I/O.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


DEPLOYED_NICE = -10  # systemd/companion@.service runs the app at Nice=-10


def _raise_priority() -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, DEPLOYED_NICE)
    except OSError:  # not permitted here: run at the default priority
        pass


@contextlib.contextmanager
def deployed_priority():
    """Run the calling thread (and the threads / processes it starts) at the unit's Nice=-10.

    Timing bounds are the product's at the priority it is deployed with; on a host shared with
    heavy jobs a default-priority process can lose the CPU for > 100 ms (measured here at load 9
    on 2 cores), which the app's own watchdog then rightly treats as a stall.
    """
    old = os.getpriority(os.PRIO_PROCESS, 0)
    _raise_priority()
    try:
        yield os.getpriority(os.PRIO_PROCESS, 0)
    finally:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, old)
        except OSError:
            pass


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class MockPx4Process:
    def __init__(self, mavsdk_port: int, log_path: Path, *extra: str):
        self.log_path = Path(log_path)
        cmd = [sys.executable, "-m", "companion.sim.px4", "--mavlink", f"udpout:127.0.0.1:{mavsdk_port}",
               "--log", str(self.log_path), "--control-port", "0", *extra]
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                                     preexec_fn=_raise_priority)
        r, _, _ = select.select([self.proc.stdout], [], [], 20.0)
        line = self.proc.stdout.readline() if r else ""
        if not line:
            self.proc.kill()
            raise RuntimeError(f"mock PX4 did not start: {self.proc.stderr.read()}")
        self.control_port = json.loads(line)["control_port"]
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.settimeout(2.0)

    def control(self, **req) -> dict:
        self._sock.sendto(json.dumps(req).encode(), ("127.0.0.1", self.control_port))
        data, _ = self._sock.recvfrom(65536)
        reply = json.loads(data)
        assert reply.get("ok"), reply
        return reply

    def records(self) -> list[dict]:
        if not self.log_path.exists():
            return []
        out = []
        for line in self.log_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:  # a line being written right now
                pass
        return out

    def setpoints(self) -> list[dict]:
        return [r for r in self.records() if r["kind"] == "setpoint"]

    def mode_requests(self, mode: str | None = None) -> list[dict]:
        return [r for r in self.records() if r["kind"] == "command" and r["command"] == 176
                and (mode is None or r.get("mode_requested") == mode)]

    def mode_changes(self) -> list[dict]:
        return [r for r in self.records() if r["kind"] == "mode"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._sock.close()
        for f in (self.proc.stdout, self.proc.stderr):
            f.close()
