#!/usr/bin/env python
"""Drive the tracker, with a profile's layers, through hostile proposals and prompts for as long as
you like -- the long form of ``tests/test_tracking_hostile_boxes.py``.

    python tools/fuzz_tracker.py [--profile indoor|outdoor|nanotrack|FILE] [--seed 0] [--frames 2000]
                                 [--weights-dir ../shared/data/models/nanotrack-v2]

Random frames (noise with coloured rectangles, new every 50 frames), 0-11 proposals a frame drawn
from slivers (1-4 px by 50-500 px, both ways), specks, boxes at the bottom-right corner, boxes beyond
or up to 3000 px larger than the 960 x 544 frame, NaN rows and plain ones; a start every 40 frames
from a random point (possibly outside the image) or a random such box; between starts the app's own
calls (``predict`` with a random gyro, ``prepare``, ``update``).  Every call must return an estimate
with a defined state: an exception ends the run with its traceback, a segfault with
``faulthandler``'s (exit code 139).  Found by such runs: CSRT's segfault on a ~40:1 box (7481e8d) and its
cv2.error on a corner box (0df456c).  Large boxes make frames slow (~0.1-0.2 s); the progress line
shows the rate.
"""

from __future__ import annotations

import argparse
import faulthandler
import sys
import time

import numpy as np

from companion.config import load_profile
from companion.messages import BoxPrompt, Detections, PointPrompt, TargetEstimate, TrackState
from companion.tracking import Tracker

W, H = 960, 544


def hostile_box(rng) -> list[float]:
    k = int(rng.integers(0, 8))
    if k == 0:
        return [rng.uniform(-50, W), rng.uniform(-50, H), rng.uniform(1, 4), rng.uniform(50, 500)]
    if k == 1:
        return [rng.uniform(-50, W), rng.uniform(-50, H), rng.uniform(50, 900), rng.uniform(1, 4)]
    if k == 2:
        return [rng.uniform(-2000, 2000), rng.uniform(-2000, 2000), rng.uniform(0, 3000), rng.uniform(0, 3000)]
    if k == 3:
        return [rng.uniform(0, W), rng.uniform(0, H), rng.uniform(0.1, 2), rng.uniform(0.1, 2)]
    if k == 4:
        return [W - rng.uniform(0, 3), H - rng.uniform(0, 3), rng.uniform(1, 50), rng.uniform(1, 50)]
    if k == 5:
        return [np.nan, rng.uniform(0, H), 20.0, 20.0]
    return [rng.uniform(0, W - 40), rng.uniform(0, H - 40), rng.uniform(8, 200), rng.uniform(8, 200)]


def frame(rng) -> np.ndarray:
    img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    for _ in range(5):
        x, y = int(rng.integers(0, W - 100)), int(rng.integers(0, H - 100))
        img[y:y + int(rng.integers(5, 100)), x:x + int(rng.integers(5, 100))] = rng.integers(0, 255, 3)
    return img


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="indoor")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--weights-dir", default="", help="nanotrack: the NanoTrack V2 ONNX folder")
    args = ap.parse_args(argv)
    faulthandler.enable()
    prof = load_profile(args.profile)
    tcfg = prof.tracker
    if args.weights_dir:
        tcfg = tcfg.model_copy(update={"template_weights_dir": args.weights_dir})
    tr = Tracker(tcfg, None)
    rng = np.random.default_rng(args.seed)
    img, t0, states = frame(rng), time.monotonic(), set()
    for i in range(args.frames):
        if i % 50 == 0:
            img = frame(rng)
        n = int(rng.integers(0, 12))
        boxes = np.array([hostile_box(rng) for _ in range(n)], np.float32).reshape(-1, 4)
        feats = rng.normal(size=(n, 32)).astype(np.float32) if rng.random() < 0.7 else None
        d = Detections(t_s=i / 30, frame_seq=i, image_size_wh_px=(W, H), boxes_xywh_px=boxes,
                       scores=np.ones(n, np.float32), features=feats)
        if i % 40 == 0:
            prompt = (PointPrompt(float(rng.uniform(-10, W + 10)), float(rng.uniform(-10, H + 10)))
                      if rng.random() < 0.5 else BoxPrompt(tuple(hostile_box(rng))))
            est = tr.start(img, d, prompt)
        else:
            tr.predict(i / 30 - 0.01, rng.normal(size=3) * 0.5)
            tr.prepare(img, i / 30)
            est = tr.update(img, d)
        if not (isinstance(est, TargetEstimate) and isinstance(est.state, TrackState)):
            print(f"frame {i}: not an estimate: {est!r}")
            return 1
        states.add(est.state.value)
        if i % 100 == 99:
            print(f"frame {i + 1}/{args.frames}  {(i + 1) / (time.monotonic() - t0):.1f} frames/s", flush=True)
    tr.close()
    print(f"ok: {args.profile} seed {args.seed}, {args.frames} frames, states seen: {sorted(states)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
