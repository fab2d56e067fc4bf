"""A small stand-in flight for the recorder tests: `python tests/flight_driver.py DIR [options]`.

It drives the real perception (oracle by default), the real Tracker and the real Recorder the way
the app does — IMU samples at 200 Hz (predict), frames at 30 Hz (perceive, select / update),
commands — against a synthetic scene (a bright box moving across a textured background, truth
boxes attached), in real time, until it is killed or ``--frames`` are done.  After each frame it
prints ``processed SEQ T_MONOTONIC`` (flushed), so a test knows how far the live run got before its SIGTERM.
Without ``--graceful`` a SIGTERM kills it at once (Python's default): the hardest case for the
recorder.  With it, SIGTERM closes the recorder first, like the app's shutdown.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import numpy as np

from companion.config import load_profile
from companion.frames import PinholeCamera
from companion.messages import AttitudeThrust, Frame, ImuSample, PointPrompt
from companion.operator.recorder import Recorder
from companion.operator.tap import RecordingTracker
from companion.perception import build_perception
from companion.tracking import Tracker

W, H = 320, 240


def scene(k: int, bg: np.ndarray) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    img = bg.copy()
    x = 60 + 120 * (0.5 + 0.5 * np.sin(k / 25.0))
    y = 90 + 30 * np.cos(k / 40.0)
    w, h = 40.0, 50.0
    img[int(y): int(y + h), int(x): int(x + w)] = (40, 40, 230)
    return img, (float(int(x)), float(int(y)), w, h)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--frames", type=int, default=100000)
    ap.add_argument("--graceful", action="store_true")
    ap.add_argument("--backend", default="oracle")
    ap.add_argument("--image-format", default="png")
    ap.add_argument("--no-tap", dest="tap", action="store_false", help="record observer events only (replay's 'events' mode)")
    a = ap.parse_args()
    prof = load_profile("indoor").with_overrides({
        "perception.backend": a.backend, "perception.oracle_noise_px": 1.5,
        "camera.width_px": W, "camera.height_px": H, "camera.cx_px": W / 2, "camera.cy_px": H / 2,
        "record.image_format": a.image_format, "record.fsync_interval_s": 0.2})
    rec = Recorder(a.dir, prof).start()
    if a.graceful:
        def on_term(*_):
            rec.close()
            sys.exit(0)
        signal.signal(signal.SIGTERM, on_term)
    perception = build_perception(prof)
    tracker = Tracker(prof.tracker, PinholeCamera.from_config(prof.camera))
    if a.tap:  # as attach_operator does in the app: every tracker call recorded, replayed one for one
        tracker = RecordingTracker(tracker, rec)
    bg = np.random.default_rng(7).integers(0, 120, (H, W, 3), dtype=np.uint8)
    t0 = time.monotonic()
    rec.on_state("connecting", "waiting_for_target", "driver start", t0)
    imu_dt, frame_every_imu = 0.005, 7  # 200 Hz IMU, a frame every 7th sample (~28.6 Hz)
    seq = 0
    for n in range(a.frames * frame_every_imu):
        t = t0 + n * imu_dt
        sleep = t - time.monotonic()
        if sleep > 0:
            time.sleep(sleep)
        gyro = np.array([0.01 * np.sin(n / 50), 0.02 * np.cos(n / 70), 0.05 * np.sin(n / 90)])
        imu = ImuSample(t_s=t, gyro_frd_radps=gyro, q_frd_to_ned=np.array([1.0, 0, 0, 0]))
        rec.on_imu(imu)
        rec.on_estimate(tracker.predict(t, gyro))
        if n % frame_every_imu:
            continue
        seq += 1
        img, truth = scene(seq, bg)
        frame = Frame(t_s=t, seq=seq, image_bgr=img, truth_box_xywh_px=truth)
        rec.on_frame(frame)
        dets = perception.process(frame, tracker.mask_box())
        rec.on_detections(frame, dets)
        if seq == 5:  # the operator clicks the target's centre
            x, y = truth[0] + truth[2] / 2, truth[1] + truth[3] / 2
            rec.on_prompt({"kind": "point", "x": x, "y": y}, t)
            est = tracker.start(img, dets, PointPrompt(x, y))
        else:
            est = tracker.update(img, dets)
        rec.on_estimate(est)
        rec.on_command(AttitudeThrust(t_s=t, q_frd_to_ned=np.array([1.0, 0, 0, 0]), thrust_01=0.5, source="hover"),
                       time.monotonic())
        print(f"processed {seq} {time.monotonic():.6f}", flush=True)
    rec.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
