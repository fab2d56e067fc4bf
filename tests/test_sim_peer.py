"""The simulator peer as a process: frames with the true box on the frame link, and a crash into the
scenario's target detected and reported through the mock's control channel (never hidden)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

pytest.importorskip("rotorpy")
pytest.importorskip("pymavlink")

from companion.sim.world import scenarios  # noqa: E402
from companion.sim.render.frame_link import SimCameraClient  # noqa: E402


def _free(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _peer(tmp_path, *extra):
    fp, mp = _free(socket.SOCK_STREAM), _free(socket.SOCK_DGRAM)
    cmd = [sys.executable, "-m", "companion.sim.drivers.peer", "--scenario", "corridor", "--seed", "0", "--profile", "indoor",
           "--mavlink", f"udpout:127.0.0.1:{mp}", "--frame-port", str(fp), "--truth-log", str(tmp_path / "truth.jsonl"),
           "--camera-rate", "10", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    ready = json.loads(line)
    return proc, fp, ready["control_port"]


def _state(port):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(2.0)
    s.sendto(json.dumps({"cmd": "state"}).encode(), ("127.0.0.1", port))
    r = json.loads(s.recv(65536))
    s.close()
    return r


def _stop(proc):
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def test_peer_serves_frames_with_the_true_box(tmp_path):
    proc, fp, cp = _peer(tmp_path)
    cli = SimCameraClient("127.0.0.1", fp)
    try:
        cli.start()
        f = None
        deadline = time.monotonic() + 20
        while f is None and time.monotonic() < deadline:
            f = cli.latest()
            time.sleep(0.02)
        assert f is not None, "no frame from the peer"
        assert f.image_bgr.shape == (544, 960, 3)
        assert f.truth_box_xywh_px is not None  # the bin is ahead at start
        assert abs(time.monotonic() - f.t_s) < 5.0  # one monotonic clock across processes
        st = _state(cp)
        assert st["ok"] and not st["crashed"]
        assert st["position_ned_m"][2] == pytest.approx(-1.5, abs=0.2)  # hovering at the scenario's start
    finally:
        cli.close()
        _stop(proc)


def test_flying_into_the_target_is_a_reported_crash(tmp_path):
    w = scenarios.build("corridor", 0)
    _, p = w.target.pose(0.0)
    proc, _fp, cp = _peer(tmp_path, "--start-ned", f"{p[0] - 0.3},{p[1]},-0.6", "--start-immediately")
    try:
        deadline = time.monotonic() + 20
        st = _state(cp)
        while not st["crashed"] and time.monotonic() < deadline:
            time.sleep(0.2)
            st = _state(cp)
        assert st["crashed"]
        rows = [json.loads(x) for x in (tmp_path / "truth.jsonl").read_text().splitlines() if x.strip()]
        assert any(r.get("collision") == "bin" for r in rows if r.get("kind") == "truth")
    finally:
        _stop(proc)


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and prctl are Linux's")
def test_the_peer_and_its_renderer_die_with_a_killed_parent(tmp_path):
    """``companion sim --clock realtime`` starts the peer with ``--parent-pid``: a ``kill -9`` of the
    parent (here a small stand-in that starts the peer the same way) ends the peer and its render
    process within seconds, instead of leaving them spinning."""
    fp, mp = _free(socket.SOCK_STREAM), _free(socket.SOCK_DGRAM)
    peer_cmd = [sys.executable, "-m", "companion.sim.drivers.peer", "--scenario", "corridor", "--seed", "0",
                "--profile", "indoor", "--mavlink", f"udpout:127.0.0.1:{mp}", "--frame-port", str(fp),
                "--camera-rate", "5"]
    parent_src = ("import os, subprocess, sys, time\n"
                  f"p = subprocess.Popen({peer_cmd!r} + ['--parent-pid', str(os.getpid())], stdout=subprocess.PIPE, text=True)\n"
                  "print(p.pid, flush=True); print(p.stdout.readline(), end='', flush=True)\n"
                  "time.sleep(600)\n")
    parent = subprocess.Popen([sys.executable, "-c", parent_src], stdout=subprocess.PIPE, text=True)
    peer_pid = int(parent.stdout.readline())
    assert json.loads(parent.stdout.readline())["ready"]  # the peer is up (its renderer started before)
    tree = [peer_pid] + _children(peer_pid)
    assert len(tree) >= 2, tree  # the peer and its render process
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait(5)
    deadline = time.monotonic() + 15
    while any(_alive(p) for p in tree) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p in tree if _alive(p)]
    for p in left:  # never leave them behind, even when the test fails
        os.kill(p, signal.SIGKILL)
    assert not left, f"still running after the parent's kill -9: {left}"
