"""A simulated flight with the operator side attached, for the live-view and recording tests.

Two processes, like `companion sim`: the simulator peer (``python -m companion.sim.drivers.peer``: mock PX4
over MAVLink/UDP + rotorpy + scenario camera on a TCP frame port) and the product itself,
``companion run --connect udpin://... --camera sim://... [--record DIR]`` (pipeline.build_app +
attach_operator).  ``Flight`` starts both, waits for the operator server, talks to the mock's
control channel and stops everything.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_profile(path: Path, http_port: int, *, backend: str = "oracle", record: dict | None = None) -> Path:
    lines = [f'extends = "{REPO / "profiles" / "indoor.toml"}"', 'name = "operator-test"',
             "[perception]", f'backend = "{backend}"', "oracle_noise_px = 1.0",
             "[prompt]", f"port = {http_port}", "liveview_max_fps = 8.0", "max_requests_per_s = 50.0",
             # 2 shared cores: generous staleness limits, so that load does not end the flight
             "[link]", "telemetry_stale_s = 1.0",
             "[safety]", "pre_offboard_stream_s = 1.2", "command_max_age_s = 0.5",
             # the oracle's one box is the target: accept it even after the jolt of the OFFBOARD start
             "[tracker]", "accept_score_min = 0.2", "reacquire_score_min = 0.2", "coast_timeout_s = 20.0"]
    if record:
        lines.append("[record]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in record.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


class Flight:
    """``with Flight(tmp, profile_path, ...) as f``: f.url, f.mock_state(), f.app (Popen)."""

    def __init__(self, tmp: Path, profile: Path, scenario: str = "corridor", record_dir: Path | None = None):
        from companion.config import load_profile

        self.tmp, self.profile, self.scenario, self.record_dir = Path(tmp), profile, scenario, record_dir
        self.http_port = load_profile(profile).prompt.port
        self.procs: list[subprocess.Popen] = []
        self.url = ""
        self.control_port = 0

    def __enter__(self) -> "Flight":
        # A failure while starting (a timeout under load, a dead peer) must not leak the two processes:
        # __exit__ does not run when __enter__ raises, and a leaked peer keeps rendering at high priority.
        try:
            return self._start()
        except BaseException:
            self.__exit__(None, None, None)
            raise

    def _start(self) -> "Flight":
        udp, fport = free_port(socket.SOCK_DGRAM), free_port()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.peer_log = open(self.tmp / "peer.log", "w")
        peer = subprocess.Popen([sys.executable, "-m", "companion.sim.drivers.peer", "--scenario", self.scenario, "--seed", "0",
                                 "--profile", str(self.profile), "--mavlink", f"udpout:127.0.0.1:{udp}",
                                 "--frame-port", str(fport), "--camera-rate", "15",
                                 "--log", str(self.tmp / "px4.jsonl"), "--truth-log", str(self.tmp / "truth.jsonl")],
                                stdout=subprocess.PIPE, stderr=self.peer_log, text=True, env=env)
        self.procs.append(peer)
        line = peer.stdout.readline()
        if not line:
            raise RuntimeError("simulator peer died: " + (self.tmp / "peer.log").read_text()[-2000:])
        self.control_port = json.loads(line)["control_port"]
        # The product itself: `companion run` (pipeline.build_app + attach_operator).
        cmd = [sys.executable, "-m", "companion", "run", "--profile", str(self.profile),
               "--connect", f"udpin://127.0.0.1:{udp}", "--camera", f"sim://127.0.0.1:{fport}"]
        if self.record_dir is not None:
            cmd += ["--record", str(self.record_dir)]
        self.app_log = open(self.tmp / "app.log", "w")
        self.app = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self.app_log, text=True, env=env)
        self.procs.append(self.app)
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.wait(lambda: self.app.poll() is None and self.status(), 90, "the operator server")
        return self

    def mock_state(self) -> dict:
        return self.control({"cmd": "state"})

    def control(self, req: dict) -> dict:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(2.0)
            s.sendto(json.dumps(req).encode(), ("127.0.0.1", self.control_port))
            return json.loads(s.recv(65536))

    def status(self) -> dict:
        import urllib.request

        with urllib.request.urlopen(self.url + "/api/status", timeout=5) as r:
            return json.loads(r.read())["status"]

    def wait(self, pred, timeout_s: float, what: str, every_s: float = 0.2):
        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            try:
                last = pred()
            except Exception as e:  # the app may still be starting
                last = e
            if last and not isinstance(last, Exception):
                return last
            time.sleep(every_s)
        if self.app.poll() is not None:
            what += f" (the app exited with {self.app.returncode})"
        raise AssertionError(f"timed out waiting for {what}: last {last!r}\n--- app log\n"
                             + (self.tmp / "app.log").read_text()[-3000:])

    def stop_app(self, sig=None, timeout_s: float = 10.0) -> int:
        import signal

        self.app.send_signal(sig or signal.SIGTERM)
        return self.app.wait(timeout=timeout_s)

    def __exit__(self, *exc) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for fh in (getattr(self, "peer_log", None), getattr(self, "app_log", None)):
            if fh is not None:
                fh.close()
