"""Does a recording replay in call order?  `python tools/probe_call_order.py [FRAMES]` (default 200).

A real Tracker (the indoor profile's layers) behind the recording decorator
(companion.operator.tap.RecordingTracker), predicts in one thread at ~2 kHz on the clock's time,
updates of frames "captured" now in another, thread switch interval 10 us (as in the app: predict on
the loop, update in the perception worker).  Then the recorded calls are re-issued on a fresh
tracker in call_seq order (tap.call_schedule, what `companion replay` does) and in written order,
and each result is compared with the live one.  Prints how many calls were written out of call_seq
order and, per order, the largest box difference.  Measured (2026-12-25, 2 cores at load ~30):
200 frames, 48 of 14913 calls written out of order; call_seq order 1.4e-13 px (float rounding: an
update's prior read before some predicts live is rebuilt after them on replay), written order
2.77 px and one state.  (300 frames: 39 of 18817; 1.1e-13 px vs 0.84 px.)
"""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from companion.config import load_profile
from companion.messages import Detections, PointPrompt
from companion.operator.tap import RecordingTracker, call_schedule
from companion.tracking import Tracker

W, H = 320, 240


def scene(n: int):
    """n + 1 frames of a textured 40x50 box moving over a textured background, and its boxes."""
    rng = np.random.default_rng(1)
    bg = rng.integers(0, 120, (H, W, 3), dtype=np.uint8)
    tex = rng.integers(120, 255, (50, 40, 3), dtype=np.uint8)
    imgs, boxes = [], []
    for s in range(n + 1):
        x, y = int(60 + 120 * (0.5 + 0.5 * np.sin(s / 25.0))), int(90 + 30 * np.cos(s / 40.0))
        im = bg.copy()
        im[y:y + 50, x:x + 40] = tex
        imgs.append(im)
        boxes.append(np.array([[x, y, 40, 50]], np.float32))
    return imgs, boxes


class ListRecorder:
    def __init__(self):
        self.events, self.lock = [], threading.Lock()

    def on_tracker_call(self, ev):
        with self.lock:
            self.events.append({"k": "trk", **ev})


def fly(cfg, imgs, boxes):
    """The live run: -> (recorded events, {frame seq: detections})."""
    rec = ListRecorder()
    trk = RecordingTracker(Tracker(cfg, None), rec)
    t0 = time.monotonic()
    dets = {0: Detections(1.0, 0, (W, H), boxes[0], np.ones(1, np.float32))}
    trk.start(imgs[0], dets[0], PointPrompt(float(boxes[0][0, 0] + 20), float(boxes[0][0, 1] + 25)))
    sys.setswitchinterval(1e-5)
    stop = threading.Event()

    def predicts():  # the clock's time at ~2 kHz (the filter's history reaches back 1024 predicts)
        while not stop.is_set():
            trk.predict(time.monotonic() - t0 + 1.0, np.array([0.0, 0.01, 0.02]))
            time.sleep(0.0005)

    th = threading.Thread(target=predicts)
    th.start()
    for s in range(1, len(imgs)):
        dets[s] = Detections(time.monotonic() - t0 + 1.0, s, (W, H), boxes[s], np.ones(1, np.float32))  # captured now
        trk.update(imgs[s], dets[s])
    stop.set()
    th.join()
    sys.setswitchinterval(0.005)
    return rec.events, dets


def replay(cfg, order, imgs, dets) -> str:
    t = Tracker(cfg, None)
    worst, big, states = 0.0, 0, 0
    for e in order:
        op, out = e["op"], e.get("result")
        if op == "predict":
            est = t.predict(e["t_s"], np.asarray(e["gyro_frd_radps"]))
        elif op == "update":
            est = t.update(imgs[e["frame_seq"]], dets[e["frame_seq"]])
        elif op == "select_point":
            est = t.start(imgs[e["frame_seq"]], dets[e["frame_seq"]], PointPrompt(e["x_px"], e["y_px"]))
        else:
            continue
        live = np.array([np.nan if v is None else v for v in out["box_xywh_px"]])
        states += est.state.value != out["state"]
        d = float(np.nanmax(np.abs(est.box_xywh_px - live))) if np.isfinite(live).any() else 0.0
        worst, big = max(worst, d), big + (d > 1e-6)
    return f"max |box diff| {worst:.3g} px, results > 1e-6 px: {big}, states differing: {states}"


def main() -> int:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 200
    cfg = load_profile("indoor").tracker
    imgs, boxes = scene(n)
    events, dets = fly(cfg, imgs, boxes)
    seqs = [e["call_seq"] for e in events]
    print(f"calls {len(events)}, written out of call_seq order: {sum(b < a for a, b in zip(seqs, seqs[1:]))}")
    sched = call_schedule(events)
    print("replay in call_seq order:", replay(cfg, [c for i in sorted(sched) for c in sched[i]], imgs, dets))
    print("replay in written order: ", replay(cfg, events, imgs, dets))
    return 0


if __name__ == "__main__":
    sys.exit(main())
