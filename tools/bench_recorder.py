"""What recording costs: `python tools/bench_recorder.py [--seconds S] [--runs N] [--baseline REV]`.

Feeds the Recorder a synthetic flight in real time -- 960x544 camera-like frames at 30 Hz with 300
detections each, the tracker's update per frame, and at 100 Hz an attitude sample, a tracker
predict (call + estimate) and a command -- and prints per run:

* ``writer CPU s / flight s``: the CPU the process spent beyond the feeding thread (the writer
  thread: serialising, JPEG encoding, compression, writing), per second of flight;
* ``feeder``: the CPU of the thread making the observer calls (message building included);
* ``MB/s`` written.

``--baseline REV`` loads ``companion/operator/recorder.py`` of git revision REV (``git show``) as a
second recorder and alternates the two, run for run, on the same messages: a side-by-side ratio on
this host at its current load.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.config import load_profile
from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate, TrackState
from companion.operator.recorder import Recorder
from companion.operator.tap import call_event

ROOT = Path(__file__).resolve().parents[1]


def load_baseline(rev: str):
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:companion/operator/recorder.py"],
                         capture_output=True, text=True, check=True).stdout
    path = Path(tempfile.mkdtemp()) / "baseline_recorder.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("baseline_recorder", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.Recorder


def messages(n_frames: int = 8):
    import cv2

    rng = np.random.default_rng(0)
    out = []
    for k in range(n_frames):  # camera-like content (smooth texture), a few distinct frames cycled
        img = cv2.GaussianBlur(rng.integers(0, 255, (544, 960, 3), dtype=np.uint8), (0, 0), 2.0)
        boxes = rng.uniform(0, 400, (300, 4)).astype(np.float32)
        out.append((img, boxes, rng.uniform(0, 1, 300).astype(np.float32)))
    return out


def fly(rec, seconds: float, msgs, legacy_events: bool) -> tuple[float, float]:
    """Real-time feed; -> (feeder thread CPU s, process CPU s) over the flight and the close."""
    p0, f0 = time.process_time(), time.thread_time()
    t0 = time.monotonic()
    tick, frame = 0, 0
    q = np.array([1.0, 0, 0, 0])
    box = np.array([400.0, 200, 60, 90])

    def trk(ev):
        rec.on_tracker_call({"k": "trk", **ev} if legacy_events else ev)

    while True:
        t_tick, t_frame = t0 + tick / 100, t0 + frame / 30
        t = min(t_tick, t_frame)
        if t - t0 >= seconds:
            break
        wait = t - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        if t_frame <= t_tick:
            img, boxes, scores = msgs[frame % len(msgs)]
            f = Frame(t_s=t, seq=frame, image_bgr=img)
            d = Detections(t_s=t, frame_seq=frame, image_size_wh_px=(960, 544), boxes_xywh_px=boxes, scores=scores)
            rec.on_frame(f)
            rec.on_detections(f, d)
            e = TargetEstimate(t_s=t, state=TrackState.TRACKING, box_xywh_px=box, velocity_pxps=np.zeros(2),
                               score=0.8, frame_seq=frame)
            trk(call_event("update", e, detections=d, img=True))
            rec.on_estimate(e)
            frame += 1
        else:
            g = np.array([0.01, 0.02, 0.03])
            rec.on_imu(ImuSample(t_s=t, gyro_frd_radps=g, q_frd_to_ned=q))
            e = TargetEstimate(t_s=t, state=TrackState.TRACKING, box_xywh_px=box, velocity_pxps=np.zeros(2),
                               score=0.8, frame_seq=frame - 1)
            trk(call_event("predict", e, t_s=t, gyro_frd_radps=g))
            rec.on_estimate(e)
            rec.on_command(AttitudeThrust(t_s=t, q_frd_to_ned=q, thrust_01=0.5, source="visual",
                                          info={"ex": 0.1, "ey": -0.2}), t)
            tick += 1
    rec.close(timeout_s=120)
    return time.thread_time() - f0, time.process_time() - p0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--runs", type=int, default=2, help="runs per recorder (alternating)")
    ap.add_argument("--baseline", default=None, metavar="REV", help="also the recorder of this git revision")
    ap.add_argument("--image-format", default="jpg")
    a = ap.parse_args()
    prof = load_profile("indoor").with_overrides({"record.image_format": a.image_format, "record.max_pending_frames": 300})
    recorders = [("this tree", Recorder, False)]
    if a.baseline:
        recorders.append((f"git {a.baseline}", load_baseline(a.baseline), True))
    msgs = messages()
    res: dict[str, list[float]] = {name: [] for name, _, _ in recorders}
    for run in range(a.runs):
        for name, cls, legacy in recorders:
            with tempfile.TemporaryDirectory() as d:
                rec = cls(Path(d) / "rec", prof, queue_max=10 ** 6).start()
                feeder, proc = fly(rec, a.seconds, msgs, legacy)
                size = sum(p.stat().st_size for p in Path(d).rglob("*") if p.is_file())
                w = (proc - feeder) / a.seconds
                res[name].append(w)
                print(f"run {run + 1} {name:>16}: writer CPU {w:.3f} s / flight s, feeder {feeder / a.seconds:.3f} s/s, "
                      f"{size / a.seconds / 1e6:5.2f} MB/s, dropped {rec.dropped or 0}", flush=True)
    if a.baseline:
        new, old = statistics.median(res["this tree"]), statistics.median(res[f"git {a.baseline}"])
        print(f"median writer CPU per flight s: this tree {new:.3f}, git {a.baseline} {old:.3f} (ratio {new / old:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
