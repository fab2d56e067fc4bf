"""What both flight drivers share: the simulator's profile, the observer that records the flight,
the operator's click, the annotated video and the outputs (report.json, app.jsonl, flight.png).

Times in the records are the app's clock: ``time.monotonic()`` in real time, simulated seconds in
lockstep; every report field is computed the same way from them (:mod:`companion.sim.report`).
"""

from __future__ import annotations

import json
import queue
import threading
from pathlib import Path

import numpy as np

from companion.sim.report import FlightRecord, build_report, series

ENGAGED_STATES = {"OFFBOARD_TRACKING", "COASTING", "LOST"}
PROMPT_RETRY_S = 2.0


def camera_from_profile(profile):
    """The simulated camera: the profile's intrinsics, mounted at ``sim.camera_mount_pitch_deg``."""
    from companion.frames import PinholeCamera

    c = profile.camera
    return PinholeCamera(c.fx_px, c.fy_px, c.cx_px, c.cy_px, c.width_px, c.height_px, profile.sim.camera_mount_pitch_deg)


def sim_profile(profile, *, perception: str, width: int | None, height: int | None, link_url: str | None = None,
                camera_source: str | None = None):
    """The profile as the simulator flies it: armed start, the simulated camera (its size, its mount),
    ``oracle`` perception when asked; gains scaled so that a small frame is a speed knob only."""
    c = profile.camera
    W, H = width or c.width_px, height or c.height_px
    sx, sy = W / c.width_px, H / c.height_px
    ov = {
        "safety.arm": True, "safety.exit_when_done": False,
        "camera.width_px": W, "camera.height_px": H, "camera.fx_px": c.fx_px * sx, "camera.fy_px": c.fy_px * sy,
        "camera.cx_px": c.cx_px * sx, "camera.cy_px": c.cy_px * sy,
        "prompt.port": 0, "record.enabled": False,
        # one camera: the app's model is the simulated one (the renderer uses sim.camera_mount_pitch_deg)
        "camera.mount_pitch_deg": profile.sim.camera_mount_pitch_deg,
        # the real-time peer's start-up (rotorpy, the world's textures) can take many seconds on a busy host
        "link.autopilot_timeout_s": max(profile.link.autopilot_timeout_s, 60.0),
    }
    if link_url is not None:
        ov["link.connect_url"] = link_url
    if camera_source is not None:
        ov["camera.source"] = camera_source
    if (W, H) != (c.width_px, c.height_px):
        # The controller's gains act on pixel errors: scale them so that a small frame is a speed
        # knob only, with the same closed loop as the profile's full-size camera.
        k = 1.0 / sx
        cc = profile.controller
        for name in ("kp_phi", "kd_phi", "kp_tau", "kd_tau", "kp_psi", "kd_psi"):
            ov[f"controller.{name}"] = getattr(cc, name) * k
        if cc.mode == "standoff":  # (the paper mode reads no stand-off field)
            ov["controller.standoff.size_noise_px"] = cc.standoff.size_noise_px * sx
    if perception == "oracle":
        # oracle = the true box (+ the profile's noise) as the tracker's input, to test control alone:
        # the pixel layers (template, learned) would re-estimate that box from the image: switched off.
        ov["tracker.lambda_template"] = 0.0
        ov["tracker.lambda_dcf"] = 0.0
        ov["tracker.template_backend"] = "off"
        ov["tracker.template_carry"] = False
        ov["perception.backend"] = "oracle"
        ov["perception.oracle_noise_px"] = profile.perception.oracle_noise_px * sx
    return profile.with_overrides(ov)


class Observer:
    """Collects what the report needs; never blocks (the video goes through its own queue)."""

    def __init__(self, rec: FlightRecord, video: "Video | None", clock):
        self.rec = rec
        self.video = video
        self.clock = clock
        self.first_truth = None  # (frame seq, box, size) of the newest frame with the target
        self.state = "CONNECTING"
        self.last_est = None
        self.latencies: list[float] = []  # capture -> detections in the app, s

    def on_frame(self, frame):
        if frame.truth_box_xywh_px is not None:
            self.first_truth = (frame.seq, frame.truth_box_xywh_px, frame.size_wh_px)

    def on_detections(self, frame, dets):
        self.rec.processed.append((frame.t_s, frame.seq, frame.truth_box_xywh_px, len(dets)))
        self.latencies.append(self.clock.now() - frame.t_s)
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
        i = cmd.info or {}
        if "timing_scale" in i:
            self.rec.bounds.append((float(sent_t_s), i.get("timing_rate_hz"), i.get("timing_latency_s"),
                                    float(i["timing_scale"]), i.get("push_bound_mps2"), i.get("closing_speed_bound_mps")))

    def on_state(self, old, new, reason, t_s):
        self.state = new
        self.rec.states.append((t_s, old, new, reason))
        if new in ENGAGED_STATES and self.rec.engaged_t_s is None:
            self.rec.engaged_t_s = t_s

    def latency_s(self, t0: float, t1: float) -> float | None:
        lat = [d for (t, *_), d in zip(self.rec.processed, self.latencies) if t0 <= t <= t1]
        return round(float(np.mean(lat)), 6) if lat else None


class Prompter:
    """The operator: clicks the true box centre on the newest frame with the target in view, while
    the app waits for a target, before the first engagement only (after a loss the app must cope
    by itself); again every 2 s while nothing got selected."""

    def __init__(self, inbox, obs: Observer, rec: FlightRecord, echo, box: bool = False):
        # box: the flight renders no pixels (oracle, no video): a blank frame has nothing to click
        # on (the click search would find no object under the click), so the operator draws the true box
        self.inbox, self.obs, self.rec, self.echo, self.box = inbox, obs, rec, echo, box

    def poll(self, now: float, app) -> None:
        from companion.io.prompt import BoxPrompt, PointPrompt

        rec, obs = self.rec, self.obs
        if obs.first_truth is None or obs.state != "WAITING_FOR_TARGET" or rec.engaged_t_s is not None:
            return
        if rec.prompt_t_s is not None and not (now - rec.prompt_t_s > PROMPT_RETRY_S
                                               and app.snapshot().track_state == "idle"):
            return
        _seq, (x, y, w, h), _wh = obs.first_truth
        try:
            if self.box:
                self.inbox.put(BoxPrompt((float(x), float(y), float(w), float(h))))
                self.echo(f"  prompt: the true box ({x:.0f}, {y:.0f}, {w:.0f}, {h:.0f}) (no pixels to click on)")
            else:
                self.inbox.put(PointPrompt(x + w / 2, y + h / 2))
                self.echo(f"  prompt: click at the true box centre ({x + w / 2:.0f}, {y + h / 2:.0f})")
            rec.prompt_t_s = now
        except ValueError as e:
            self.echo(f"  prompt rejected: {e}")


class Video:
    """track.mp4 written by a thread (white: detections, red: the tracked target, thin green: the
    true box).  ``lossless``: the producer waits for the writer (lockstep: every frame, the flight
    unaffected); else frames it cannot keep up with are skipped and counted (real time)."""

    def __init__(self, path: Path, fps: float, lossless: bool = False):
        self.path, self.fps, self.lossless = path, fps, lossless
        self.q: queue.Queue = queue.Queue(maxsize=8)
        self.skipped = 0
        self.written = 0
        self._t = threading.Thread(target=self._run, name="sim-video", daemon=True)
        self._t.start()

    def put(self, frame, dets, est) -> None:
        if self.lossless:
            self.q.put((frame, dets, est))
            return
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
        self._t.join(timeout=60)


def write_outputs(out: Path, *, scenario: str, profile_name: str, seed: int, perception: str, prof, rec: FlightRecord,
                  wall_time_s: float, app_end_state: str, extra: dict, echo) -> dict:
    """report.json, app.jsonl and flight.png in ``out`` from its px4.jsonl / truth.jsonl and ``rec``."""
    from companion.sim.plots import flight_png

    import os

    cam = prof.camera
    extra = dict(extra)
    try:  # the host's load when the flight ended: real-time flights and speeds depend on it
        extra["host_load_1min"] = round(os.getloadavg()[0], 2)
    except OSError:
        extra["host_load_1min"] = None
    px4_log, truth_log = out / "px4.jsonl", out / "truth.jsonl"
    rep = build_report(scenario=scenario, profile=profile_name, seed=seed, px4_log=px4_log, truth_log=truth_log,
                       rec=rec, camera_wh=(cam.width_px, cam.height_px), principal_px=(cam.cx_px, cam.cy_px),
                       perception=perception, wall_time_s=wall_time_s, app_end_state=app_end_state, extra=extra)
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
