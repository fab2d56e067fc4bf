"""The tracker with the shipped profile's layers (CSRT, the learned correlation filter, the colour
layer) on hostile proposals and prompts: slivers, specks, boxes at the corners, beyond the image,
NaN.  OpenCV's CSRT segfaulted on a 40:1 box and raised on a corner box (the process died / a start
selected nothing); every call must return an estimate with a defined state."""

import numpy as np

from companion.config import load_profile
from companion.messages import BoxPrompt, Detections, PointPrompt, TargetEstimate, TrackState
from companion.tracking import Tracker

W, H = 640, 360


def _hostile(rng) -> list[float]:
    k = int(rng.integers(0, 7))
    if k == 0:  # a sliver, tall or wide
        return [rng.uniform(0, W), rng.uniform(0, H), rng.uniform(1, 4), rng.uniform(50, 350)]
    if k == 1:
        return [rng.uniform(0, W), rng.uniform(0, H), rng.uniform(50, 600), rng.uniform(1, 4)]
    if k == 2:  # a speck
        return [rng.uniform(0, W), rng.uniform(0, H), rng.uniform(0.1, 2), rng.uniform(0.1, 2)]
    if k == 3:  # at the bottom-right corner
        return [W - rng.uniform(0, 3), H - rng.uniform(0, 3), rng.uniform(1, 20), rng.uniform(1, 20)]
    if k == 4:  # beyond the image, or larger than it
        return [rng.uniform(-900, 900), rng.uniform(-500, 500), rng.uniform(0, 1300), rng.uniform(0, 700)]
    if k == 5:
        return [np.nan, 10.0, 20.0, 20.0]
    return [rng.uniform(0, W - 60), rng.uniform(0, H - 60), rng.uniform(8, 120), rng.uniform(8, 120)]


def test_hostile_boxes_and_prompts_give_estimates_never_an_exception():
    rng = np.random.default_rng(3)
    tr = Tracker(load_profile("indoor").tracker, None)
    states = set()
    for i in range(160):
        if i % 20 == 0:
            img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
            for _ in range(4):
                x, y = int(rng.integers(0, W - 80)), int(rng.integers(0, H - 80))
                img[y:y + int(rng.integers(5, 80)), x:x + int(rng.integers(5, 80))] = rng.integers(0, 255, 3)
        n = int(rng.integers(0, 8))
        boxes = np.array([_hostile(rng) for _ in range(n)], np.float32).reshape(-1, 4)
        feats = rng.normal(size=(n, 16)).astype(np.float32)
        d = Detections(t_s=i / 30, frame_seq=i, image_size_wh_px=(W, H), boxes_xywh_px=boxes,
                       scores=np.ones(n, np.float32), features=feats)
        if i % 16 == 0:
            prompt = (PointPrompt(float(rng.uniform(-5, W + 5)), float(rng.uniform(-5, H + 5))) if i % 32
                      else BoxPrompt(tuple(_hostile(rng))))
            est = tr.start(img, d, prompt)
        else:
            tr.predict(i / 30 - 0.005, rng.normal(size=3) * 0.3)
            est = tr.update(img, d)
        assert isinstance(est, TargetEstimate) and isinstance(est.state, TrackState)
        states.add(est.state)
    assert TrackState.TRACKING in states  # the starts took
