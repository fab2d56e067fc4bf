"""`companion sim --clock realtime`: the real app, unmodified, against the simulator peer process.

1. the profile with the simulator's overrides (safety.arm = true, the link on a fresh UDP port,
   the camera ``sim://127.0.0.1:PORT`` at the requested size, perception ``oracle`` if asked) is
   written to DIR/profile.toml; the peer (:mod:`companion.sim.drivers.peer`) starts from it as a
   subprocess that dies with this one;
2. the app runs in this process (``pipeline.build_app``, as ``companion run`` builds it), through
   MAVSDK over UDP on 127.0.0.1;
3. on the first frame with the target in view, a click at the true box centre goes to the app's
   prompt inbox; the flight lasts ``duration_s`` from the first OFFBOARD engagement, then
   ``request_stop()``; a line of progress per second;
4. DIR/report.json, DIR/flight.png, DIR/track.mp4 (white: detections, red: the tracked target,
   thin green: the true box), plus the logs (px4.jsonl, truth.jsonl, peer.log).
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from companion.sim.drivers.common import Observer, Prompter, Video, sim_profile, write_outputs
from companion.sim.report import FlightRecord


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class _Tail:
    """The newest ``truth`` record of the peer's ground-truth log (read incrementally)."""

    def __init__(self, path: Path):
        self.path, self.pos, self.last = path, 0, None

    def poll(self):
        try:
            with open(self.path, "r", encoding="utf-8") as f:
                f.seek(self.pos)
                chunk = f.read()
        except OSError:
            return self.last
        cut = chunk.rfind("\n")
        if cut < 0:
            return self.last
        self.pos += len(chunk[: cut + 1].encode("utf-8"))
        for line in reversed(chunk[:cut].splitlines()):
            if '"kind":"truth"' in line:
                try:
                    self.last = json.loads(line)
                except json.JSONDecodeError:
                    continue
                break
        return self.last


def _build_app(profile, inbox, observers):
    """The app (pipeline.build_app, as `companion run` builds it) on the peer's frame link."""
    from companion.pipeline import build_app
    from companion.sim.render.frame_link import SimCameraClient

    host, port = profile.camera.source.split("://", 1)[1].rsplit(":", 1)
    return build_app(profile, camera=SimCameraClient(host, int(port), profile.camera), inbox=inbox,
                     observers=observers, handle_signals=False)


def run_sim(profile_name: str, scenario: str, *, duration_s: float = 20.0, seed: int = 0, out_dir="sim_out",
            perception: str = "pipeline", video: bool = True, width: int | None = None, height: int | None = None,
            engage_timeout_s: float = 45.0, render: str = "demand", record_dir: str | None = None,
            liveview: bool = True, overrides: dict | None = None, echo=print) -> dict:
    from companion.clock import MONOTONIC
    from companion.config import load_profile, profile_to_toml
    from companion.io.prompt import PromptInbox
    from companion.sim.world import scenarios

    t_wall0 = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenarios.build(scenario, seed)  # validates the name early
    base = load_profile(profile_name)
    if overrides:
        base = base.with_overrides(overrides)
    mav_port, frame_port = free_port(), free_port(socket.SOCK_STREAM)
    prof = sim_profile(base, perception=perception, width=width, height=height,
                       link_url=f"udpin://127.0.0.1:{mav_port}", camera_source=f"sim://127.0.0.1:{frame_port}")
    prof_path, px4_log, truth_log = _fresh_outputs(out, profile_to_toml(prof))
    rec = FlightRecord()
    vid = Video(out / "track.mp4", prof.sim.camera_rate_hz) if video else None
    obs = Observer(rec, vid, MONOTONIC)
    inbox = PromptInbox((prof.camera.width_px, prof.camera.height_px))
    prompter = Prompter(inbox, obs, rec, echo)
    app = _build_app(prof, inbox, [obs])
    # the operator side, as in `companion run`: live view + JSON API (any free port), optional recording
    from companion.operator import attach_operator

    op = attach_operator(app, prof if liveview else prof.with_overrides({"prompt.liveview_enabled": False}),
                         record_dir=record_dir, argv=sys.argv)
    echo(f"companion sim: REAL TIME (the app over MAVSDK/UDP against the peer process, on the host's clock): "
         f"scenario {scenario} (seed {seed}), profile {profile_name}, perception {perception}, "
         f"camera {prof.camera.width_px}x{prof.camera.height_px} rendered at {prof.sim.camera_rate_hz:g} Hz "
         f"(sim.camera_rate_hz: below the camera's 60 Hz, as the renderer and the app share 2 cores here), "
         f"flight {duration_s:g} s after OFFBOARD; render mode {render}")
    peer, peer_err = _start_peer(out, scenario, seed, render, prof_path, px4_log, truth_log, mav_port, frame_port)
    tail = _Tail(truth_log)
    end_state = ["?"]

    async def main() -> None:
        async with op:
            if op.server is not None:
                echo(f"  live view: {op.server.url}")
            if record_dir:
                echo(f"  recording to {record_dir}")
            end_state[0] = await _fly(app, peer, prompter, rec, tail, out / "peer.log", duration_s=duration_s,
                                      t_wall0=t_wall0, engage_timeout_s=engage_timeout_s, echo=echo)

    try:
        asyncio.run(main())
    finally:
        _stop_peer(peer)
        peer_err.close()
        if vid is not None:
            vid.close()
    return write_outputs(out, scenario=scenario, profile_name=profile_name, seed=seed, perception=perception,
                         prof=prof, rec=rec, wall_time_s=time.monotonic() - t_wall0,
                         app_end_state=end_state[0], extra=_realtime_extra(rec, obs, vid, app, prof, duration_s, t_wall0),
                         echo=echo)


def _start_peer(out: Path, scenario: str, seed: int, render: str, prof_path: Path, px4_log: Path, truth_log: Path,
                mav_port: int, frame_port: int):
    """The simulator peer process (mock PX4 + rotorpy + renderer), its stderr to DIR/peer.log."""
    cmd = [sys.executable, "-m", "companion.sim.drivers.peer", "--parent-pid", str(os.getpid()),
           "--scenario", scenario, "--seed", str(seed),
           "--profile", str(prof_path), "--mavlink", f"udpout:127.0.0.1:{mav_port}", "--log", str(px4_log),
           "--frame-port", str(frame_port), "--truth-log", str(truth_log), "--render", render]
    peer_err = open(out / "peer.log", "w", encoding="utf-8")
    peer = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=peer_err, text=True, env=dict(os.environ))
    return peer, peer_err


def _realtime_extra(rec: FlightRecord, obs: Observer, vid, app, prof, duration_s: float, t_wall0: float) -> dict:
    """The real-time flight's own report fields: the perception rate and latency it got, the video, counters."""
    t0 = rec.engaged_t_s if rec.engaged_t_s is not None else t_wall0
    t1 = rec.end_t_s if rec.end_t_s is not None else time.monotonic()
    n_win = sum(1 for (t, *_r) in rec.processed if t0 <= t <= t1)
    return {"clock": "realtime", "requested_duration_s": duration_s, "camera_rate_hz": prof.sim.camera_rate_hz,
            "perception_rate_hz": round(n_win / (t1 - t0), 2) if t1 > t0 else None,
            "perception_latency_s": obs.latency_s(t0, t1), "perception_latency_model": "this host, real time",
            "real_time_factor": 1.0, "video_frames": vid.written if vid else 0,
            "video_skipped": vid.skipped if vid else 0, "counters": app.counters.as_dict()}


def _fresh_outputs(out: Path, profile_toml: str) -> tuple[Path, Path, Path]:
    """DIR/profile.toml written (the peer reads it), an earlier flight's logs and video removed."""
    prof_path = out / "profile.toml"
    prof_path.write_text(profile_toml, encoding="utf-8")
    px4_log, truth_log = out / "px4.jsonl", out / "truth.jsonl"
    for p in (px4_log, truth_log, out / "track.mp4"):
        if p.exists():
            p.unlink()
    return prof_path, px4_log, truth_log


def _echo_peer_exit(code: int, log_path: Path, echo) -> None:
    echo(f"  the simulator peer exited (code {code}); its log {log_path} ends:")
    try:
        for line in log_path.read_text(encoding="utf-8").splitlines()[-8:]:
            echo(f"    {line}")
    except OSError:
        pass


def _progress_line(t_s: float, engaged: bool, snap, n_frames: int, truth: dict | None) -> str:
    """The once-a-second line: flight time (or start-up time), the app's states, the truth's range."""
    tt = f"t={t_s:5.1f}s" if engaged else f"start {t_s:4.1f}s"
    phys = ""
    if truth is not None:
        d = float(np.linalg.norm(np.subtract(truth["pos"], truth["target_pos"])))
        phys = (f"dist {d:5.1f} m alt {-truth['pos'][2]:4.1f} m speed {np.linalg.norm(truth['vel']):4.1f} m/s"
                + (" CRASHED" if truth["crashed"] else ""))
    return (f"  {tt} {snap.flight_state:<18} track {snap.track_state:<8} mode {snap.flight_mode:<9} "
            f"frames {n_frames:5d} {phys}")


def _stop_peer(peer: subprocess.Popen) -> None:
    if peer.poll() is None:
        peer.terminate()
        try:
            peer.wait(5)
        except subprocess.TimeoutExpired:
            peer.kill()
            peer.wait(5)


async def _fly(app, peer: subprocess.Popen, prompter, rec: FlightRecord, tail: _Tail, peer_log: Path, *,
               duration_s: float, t_wall0: float, engage_timeout_s: float, echo) -> str:
    """Run the app until it stops: the click when the target is in view, the flight window of
    ``duration_s`` from the first OFFBOARD engagement, a stop when the peer dies or nothing engages,
    a progress line a second.  Returns the app's end state and reason."""
    run_task = asyncio.ensure_future(app.run())
    t_last = 0.0
    stop_at = None
    peer_gone = False
    while not run_task.done():
        await asyncio.sleep(0.05)
        now = time.monotonic()
        if peer.poll() is not None and not peer_gone:
            peer_gone = True
            _echo_peer_exit(peer.returncode, peer_log, echo)
            app.request_stop("simulator peer exited")
        prompter.poll(now, app)
        if rec.engaged_t_s is not None and stop_at is None:
            stop_at = rec.engaged_t_s + duration_s
        if stop_at is not None and now >= stop_at and rec.end_t_s is None:
            rec.end_t_s = now  # the flight window ends here, before the hand-back
            app.request_stop("simulated flight complete")
        if stop_at is None and now - t_wall0 > engage_timeout_s:
            app.request_stop(f"no OFFBOARD within {engage_timeout_s:g} s")
        if now - t_last >= 1.0:
            t_last = now
            echo(_progress_line(now - (rec.engaged_t_s or t_wall0), rec.engaged_t_s is not None, app.snapshot(),
                                len(rec.processed), tail.poll()))
    if rec.end_t_s is None:
        rec.end_t_s = time.monotonic()
    end_state = f"{app.state.value}: {app.last_reason}"
    try:
        rec.frames_dropped = int(getattr(app.camera, "dropped", 0))
    except Exception:
        pass
    await run_task
    return end_state
