"""`companion sim`: the real app, unmodified, against the simulator peer process.

1. the profile with the simulator's overrides (safety.arm = true, the link on a fresh UDP port,
   the camera ``sim://127.0.0.1:PORT`` at the requested size, perception ``oracle`` if asked) is
   written to DIR/profile.toml; the peer (:mod:`companion.sim.peer`) starts from it as a subprocess;
2. the app runs in this process (``pipeline.build_app`` when present, else the same parts by hand),
   through MAVSDK over UDP on 127.0.0.1;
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
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from companion.sim.report import FlightRecord, build_report, series

ENGAGED_STATES = {"OFFBOARD_TRACKING", "COASTING", "LOST"}


def free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class _Observer:
    """Collects what the report needs; never blocks (the video goes through a bounded queue)."""

    def __init__(self, rec: FlightRecord, video: "_Video | None"):
        self.rec = rec
        self.video = video
        self.first_truth = None  # (frame seq, box)
        self.state = "CONNECTING"
        self.last_est = None

    def on_frame(self, frame):
        if frame.truth_box_xywh_px is not None:
            self.first_truth = (frame.seq, frame.truth_box_xywh_px, frame.size_wh_px)  # the newest, in fact

    def on_detections(self, frame, dets):
        self.rec.processed.append((frame.t_s, frame.seq, frame.truth_box_xywh_px, len(dets)))
        if self.video is not None:
            self.video.put(frame, dets, self.last_est)

    def on_estimate(self, est):
        self.last_est = est
        self.rec.estimates.append((est.t_s, est.state.value, [float(x) for x in est.box_xywh_px], int(est.frame_seq)))

    def on_imu(self, imu):
        pass

    def on_command(self, cmd, sent_t_s):
        from companion.sim.plots import rpy

        r, p, y = rpy(cmd.q_frd_to_ned)
        self.rec.commands.append((float(sent_t_s), float(cmd.thrust_01), r, p, y))

    def on_state(self, old, new, reason, t_s):
        self.state = new
        self.rec.states.append((t_s, old, new, reason))
        if new in ENGAGED_STATES and self.rec.engaged_t_s is None:
            self.rec.engaged_t_s = t_s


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


class _Video:
    """track.mp4 written by a thread; frames it cannot keep up with are skipped (counted)."""

    def __init__(self, path: Path, fps: float):
        self.path, self.fps = path, fps
        self.q: queue.Queue = queue.Queue(maxsize=8)
        self.skipped = 0
        self.written = 0
        self._t = threading.Thread(target=self._run, name="sim-video", daemon=True)
        self._t.start()

    def put(self, frame, dets, est) -> None:
        try:
            self.q.put_nowait((frame, dets, est))
        except queue.Full:
            self.skipped += 1

    def _run(self) -> None:
        import cv2

        w = None
        while True:
            item = self.q.get()
            if item is None:
                break
            frame, dets, est = item
            img = frame.image_bgr.copy()
            if w is None:
                h, wd = img.shape[:2]
                w = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (wd, h))
            for b in np.asarray(dets.boxes_xywh_px)[:100]:
                x, y, bw, bh = (int(round(v)) for v in b)
                cv2.rectangle(img, (x, y), (x + bw, y + bh), (255, 255, 255), 1)
            if frame.truth_box_xywh_px is not None:
                x, y, bw, bh = (int(round(v)) for v in frame.truth_box_xywh_px)
                cv2.rectangle(img, (x, y), (x + bw, y + bh), (0, 200, 0), 1)
            if est is not None and est.state.value in ("tracking", "coasting"):
                x, y, bw, bh = (int(round(v)) for v in est.box_xywh_px)
                cv2.rectangle(img, (x, y), (x + bw, y + bh), (0, 0, 255), 2)
                cv2.putText(img, est.state.value, (x, max(12, y - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 255), 1)
            cv2.putText(img, f"seq {frame.seq}", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
            w.write(img)
            self.written += 1
        if w is not None:
            w.release()

    def close(self) -> None:
        self.q.put(None)
        self._t.join(timeout=30)


def sim_profile(profile, *, mav_port: int, frame_port: int, perception: str, width: int | None, height: int | None):
    c = profile.camera
    W, H = width or c.width_px, height or c.height_px
    sx, sy = W / c.width_px, H / c.height_px
    ov = {
        "safety.arm": True, "safety.exit_when_done": False,
        "link.connect_url": f"udpin://127.0.0.1:{mav_port}",
        "camera.source": f"sim://127.0.0.1:{frame_port}",
        "camera.width_px": W, "camera.height_px": H, "camera.fx_px": c.fx_px * sx, "camera.fy_px": c.fy_px * sy,
        "camera.cx_px": c.cx_px * sx, "camera.cy_px": c.cy_px * sy,
        "prompt.port": 0, "record.enabled": False,
        # one camera: the app's model is the simulated one (the peer renders with sim.camera_mount_pitch_deg)
        "camera.mount_pitch_deg": profile.sim.camera_mount_pitch_deg,
        # the peer's start-up (rotorpy, the world's textures) can take many seconds on a busy host
        "link.autopilot_timeout_s": max(profile.link.autopilot_timeout_s, 60.0),
    }
    if (W, H) != (c.width_px, c.height_px):
        # The controller's gains act on pixel errors: scale them so that a small frame is a speed
        # knob only, with the same closed loop as the profile's full-size camera.
        k = 1.0 / sx
        cc = profile.controller
        for name in ("kp_phi", "kd_phi", "kp_tau", "kd_tau", "kp_psi", "kd_psi"):
            ov[f"controller.{name}"] = getattr(cc, name) * k
            if getattr(cc.standoff, name, None) is not None:
                ov[f"controller.standoff.{name}"] = getattr(cc.standoff, name) * k
        ov["controller.standoff.size_noise_px"] = cc.standoff.size_noise_px * sx
    if perception == "oracle":
        # oracle = the true box (+ the profile's noise) as the tracker's input, to test control alone:
        # the pixel template layer would re-estimate that box from the image, so it is switched off.
        ov["tracker.lambda_template"] = 0.0
        ov["tracker.template_backend"] = "off"
        ov["tracker.template_carry"] = False
        ov["perception.backend"] = "oracle"
        ov["perception.oracle_noise_px"] = profile.perception.oracle_noise_px * sx
    return profile.with_overrides(ov)


def _build_app(profile, inbox, observers):
    """pipeline.build_app when it exists, else the same parts assembled here."""
    try:
        from companion.pipeline import build_app  # the spine's assembly
    except ImportError:
        build_app = None
    if build_app is not None:
        try:
            return build_app(profile, inbox=inbox, observers=observers, handle_signals=False)
        except ImportError:  # a stage it needs (companion.io.camera) is not there yet
            pass
    from companion.app import App
    from companion.control.visual_controller import VisualController
    from companion.frames import PinholeCamera
    from companion.perception import build_perception
    from companion.sim.frame_link import SimCameraClient
    from companion.tracking.tracker import Tracker

    cam_model = PinholeCamera.from_config(profile.camera)
    hostport = profile.camera.source.split("://", 1)[1]
    host, port = hostport.rsplit(":", 1)
    return App(profile, command_source=VisualController(profile.controller, cam_model),
               camera=SimCameraClient(host, int(port), profile.camera), perception=build_perception(profile),
               tracker=Tracker(profile.tracker, cam_model), inbox=inbox, observers=observers, handle_signals=False)


def run_sim(profile_name: str, scenario: str, *, duration_s: float = 20.0, seed: int = 0, out_dir="sim_out",
            perception: str = "pipeline", video: bool = True, width: int | None = None, height: int | None = None,
            engage_timeout_s: float = 45.0, render: str = "demand", record_dir: str | None = None,
            liveview: bool = True, echo=print) -> dict:
    from companion.config import load_profile, profile_to_toml
    from companion.io.prompt import PointPrompt, PromptInbox
    from companion.sim import scenarios
    from companion.sim.plots import flight_png

    t_wall0 = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenarios.build(scenario, seed)  # validates the name early
    base = load_profile(profile_name)
    mav_port, frame_port = free_port(), free_port(socket.SOCK_STREAM)
    prof = sim_profile(base, mav_port=mav_port, frame_port=frame_port, perception=perception, width=width, height=height)
    prof_path = out / "profile.toml"
    prof_path.write_text(profile_to_toml(prof), encoding="utf-8")
    px4_log, truth_log = out / "px4.jsonl", out / "truth.jsonl"
    for p in (px4_log, truth_log, out / "track.mp4"):
        if p.exists():
            p.unlink()
    rec = FlightRecord()
    vid = _Video(out / "track.mp4", prof.sim.camera_rate_hz) if video else None
    obs = _Observer(rec, vid)
    inbox = PromptInbox((prof.camera.width_px, prof.camera.height_px))
    app = _build_app(prof, inbox, [obs])
    # the operator side, as in `companion run`: live view + JSON API (any free port), optional recording
    from companion.operator import attach_operator

    op = attach_operator(app, prof if liveview else prof.with_overrides({"prompt.liveview_enabled": False}),
                         record_dir=record_dir, argv=sys.argv)
    echo(f"companion sim: scenario {scenario} (seed {seed}), profile {profile_name}, perception {perception}, "
         f"camera {prof.camera.width_px}x{prof.camera.height_px} rendered at {prof.sim.camera_rate_hz:g} Hz "
         f"(sim.camera_rate_hz: below the camera's 60 Hz, as the renderer and the app share 2 cores here), "
         f"flight {duration_s:g} s after OFFBOARD; render mode {render}")
    env = dict(os.environ)
    cmd = [sys.executable, "-m", "companion.sim.peer", "--scenario", scenario, "--seed", str(seed),
           "--profile", str(prof_path), "--mavlink", f"udpout:127.0.0.1:{mav_port}", "--log", str(px4_log),
           "--frame-port", str(frame_port), "--truth-log", str(truth_log), "--render", render]
    peer_err = open(out / "peer.log", "w", encoding="utf-8")
    peer = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=peer_err, text=True, env=env)
    result = {"app_end_state": "?"}

    tail = _Tail(truth_log)
    peer_gone: list = []

    async def main() -> None:
        async with op:
            if op.server is not None:
                echo(f"  live view: {op.server.url}")
            if record_dir:
                echo(f"  recording to {record_dir}")
            await _fly()

    async def _fly() -> None:
        run_task = asyncio.ensure_future(app.run())
        t_last = 0.0
        stop_at = None
        while not run_task.done():
            await asyncio.sleep(0.05)
            now = time.monotonic()
            if peer.poll() is not None and not peer_gone:
                peer_gone.append(peer.returncode)
                echo(f"  the simulator peer exited (code {peer.returncode}); its log {out / 'peer.log'} ends:")
                try:
                    for line in (out / "peer.log").read_text(encoding="utf-8").splitlines()[-8:]:
                        echo(f"    {line}")
                except OSError:
                    pass
                app.request_stop("simulator peer exited")
            # click once; again every 2 s while nothing got selected (before the first engagement only:
            # after a loss the app must cope by itself)
            if (obs.first_truth is not None and obs.state == "WAITING_FOR_TARGET" and rec.engaged_t_s is None
                    and (rec.prompt_t_s is None or (now - rec.prompt_t_s > 2.0 and app.snapshot().track_state == "idle"))):
                _seq, (x, y, w, h), _wh = obs.first_truth
                try:
                    inbox.put(PointPrompt(x + w / 2, y + h / 2))
                    rec.prompt_t_s = now
                    echo(f"  prompt: click at the true box centre ({x + w / 2:.0f}, {y + h / 2:.0f})")
                except ValueError as e:
                    echo(f"  prompt rejected: {e}")
            if rec.engaged_t_s is not None and stop_at is None:
                stop_at = rec.engaged_t_s + duration_s
            if stop_at is not None and now >= stop_at and rec.end_t_s is None:
                rec.end_t_s = now  # the flight window ends here, before the hand-back
                app.request_stop("simulated flight complete")
            if stop_at is None and now - t_wall0 > engage_timeout_s:
                app.request_stop(f"no OFFBOARD within {engage_timeout_s:g} s")
            if now - t_last >= 1.0:
                t_last = now
                snap = app.snapshot()
                tt = f"t={now - rec.engaged_t_s:5.1f}s" if rec.engaged_t_s else f"start {now - t_wall0:4.1f}s"
                tr = tail.poll()
                phys = ""
                if tr is not None:
                    d = float(np.linalg.norm(np.subtract(tr["pos"], tr["target_pos"])))
                    phys = (f"dist {d:5.1f} m alt {-tr['pos'][2]:4.1f} m speed {np.linalg.norm(tr['vel']):4.1f} m/s"
                            + (" CRASHED" if tr["crashed"] else ""))
                echo(f"  {tt} {snap.flight_state:<18} track {snap.track_state:<8} mode {snap.flight_mode:<9} "
                     f"frames {len(rec.processed):5d} {phys}")
        if rec.end_t_s is None:
            rec.end_t_s = time.monotonic()
        result["app_end_state"] = f"{app.state.value}: {app.last_reason}"
        try:
            rec.frames_dropped = int(getattr(app.camera, "dropped", 0))
        except Exception:
            pass
        await run_task

    try:
        asyncio.run(main())
    finally:
        if peer.poll() is None:
            peer.terminate()
            try:
                peer.wait(5)
            except subprocess.TimeoutExpired:
                peer.kill()
                peer.wait(5)
        peer_err.close()
        if vid is not None:
            vid.close()
    cam = prof.camera
    rep = build_report(scenario=scenario, profile=profile_name, seed=seed, px4_log=px4_log, truth_log=truth_log,
                       rec=rec, camera_wh=(cam.width_px, cam.height_px), principal_px=(cam.cx_px, cam.cy_px),
                       perception=perception, wall_time_s=time.monotonic() - t_wall0,
                       app_end_state=result["app_end_state"],
                       extra={"requested_duration_s": duration_s, "camera_rate_hz": prof.sim.camera_rate_hz,
                              "video_frames": vid.written if vid else 0, "video_skipped": vid.skipped if vid else 0})
    (out / "report.json").write_text(json.dumps(rep, indent=2) + "\n", encoding="utf-8")
    with open(out / "app.jsonl", "w", encoding="utf-8") as f:  # what the app did, for a closer look
        for kind, rows in (("processed", rec.processed), ("estimate", rec.estimates), ("command", rec.commands),
                           ("state", rec.states)):
            for r in rows:
                f.write(json.dumps({"kind": kind, "v": r}) + "\n")
    try:
        flight_png(out / "flight.png", series(truth_log, rec, (cam.cx_px, cam.cy_px)),
                   f"{scenario} / {profile_name} / {perception} / seed {seed}")
    except Exception as e:  # a plot must not lose the report
        echo(f"  flight.png failed: {e}")
    return rep
