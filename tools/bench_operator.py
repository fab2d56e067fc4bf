"""What the operator side costs the app: `python tools/bench_operator.py [--frames N]`.

Prints, side by side on this machine:
* the cost of one observer call on the app's threads (recorder / live view vs a no-op observer):
  the only work they add to the control loop and the perception worker;
* the writer thread's throughput (960x544 frames as JPEG and PNG + the events of a 100 Hz loop);
* the live view's annotate + JPEG encode per frame (in its own thread, at most liveview_max_fps).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from companion.config import load_profile
from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate, TrackState
from companion.operator.liveview import LiveView, annotate
from companion.operator.recorder import Recorder


class Noop:
    def on_frame(self, f): pass
    def on_detections(self, f, d): pass
    def on_estimate(self, e): pass
    def on_imu(self, i): pass
    def on_command(self, c, t): pass


def messages(n: int):
    rng = np.random.default_rng(0)
    import cv2

    # camera-like content (smooth texture); pure noise would be the worst case for the encoders
    img = cv2.GaussianBlur(rng.integers(0, 255, (544, 960, 3), dtype=np.uint8), (0, 0), 2.0)
    for k in range(n):
        f = Frame(t_s=k / 30, seq=k, image_bgr=img)
        d = Detections(t_s=f.t_s, frame_seq=k, image_size_wh_px=(960, 544),
                       boxes_xywh_px=rng.uniform(0, 400, (300, 4)).astype(np.float32), scores=np.ones(300, np.float32))
        e = TargetEstimate(t_s=f.t_s, state=TrackState.TRACKING, box_xywh_px=np.array([400.0, 200, 60, 90]),
                           velocity_pxps=np.zeros(2), frame_seq=k)
        i = ImuSample(t_s=f.t_s, gyro_frd_radps=np.zeros(3), q_frd_to_ned=np.array([1.0, 0, 0, 0]))
        c = AttitudeThrust(t_s=f.t_s, q_frd_to_ned=np.array([1.0, 0, 0, 0]), thrust_01=0.5, source="visual")
        yield f, d, e, i, c


def call_cost(obs, n: int) -> float:
    """Mean microseconds per observer call (one frame = frame + detections + 3x (imu, estimate, command))."""
    msgs = list(messages(n))
    t0 = time.perf_counter()
    calls = 0
    for f, d, e, i, c in msgs:
        obs.on_frame(f)
        obs.on_detections(f, d)
        calls += 2
        for _ in range(3):
            obs.on_imu(i)
            obs.on_estimate(e)
            obs.on_command(c, f.t_s)
            calls += 3
    return (time.perf_counter() - t0) / calls * 1e6


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    a = ap.parse_args()
    n = a.frames
    base = call_cost(Noop(), n)
    print(f"observer call, no-op observer:      {base:7.2f} us")
    for fmt in ("jpg", "png"):
        with tempfile.TemporaryDirectory() as d:
            prof = load_profile("indoor").with_overrides({"record.image_format": fmt, "record.max_pending_frames": 10000})
            rec = Recorder(d, prof, queue_max=10 ** 6).start()
            us = call_cost(rec, n)
            t0 = time.perf_counter()
            rec.close(timeout_s=600)
            drain = time.perf_counter() - t0
            print(f"observer call, recorder ({fmt}):       {us:7.2f} us  ({us / base:5.1f}x no-op)")
            print(f"  writer: {n} frames of 960x544 + {n * 11} events drained in {drain:5.2f} s after the calls "
                  f"(>= {n / max(drain, 1e-9):5.1f} frames/s); dropped {rec.dropped}")
    lv = LiveView()
    print(f"observer call, live view:            {call_cost(lv, n):7.2f} us  ({call_cost(lv, n) / base:5.1f}x no-op)")
    import cv2

    f, d, e, _, _ = next(messages(1))
    t0 = time.perf_counter()
    for _ in range(20):
        ok, buf = cv2.imencode(".jpg", annotate(f.image_bgr, d, e, "status"), [int(cv2.IMWRITE_JPEG_QUALITY), 70])
    print(f"live view annotate (300 boxes) + JPEG q70, 960x544: {(time.perf_counter() - t0) / 20 * 1e3:6.2f} ms per frame "
          f"({len(buf) / 1024:.0f} kB), in its own thread, at most liveview_max_fps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
