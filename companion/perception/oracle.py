"""The oracle perception: the frame's true box plus seeded Gaussian noise; no features.

Used by the simulator's ``--perception oracle`` to test tracking / control without detector
errors.  One box (score 1) when the true box overlaps the frame, none when it is None or
entirely outside.  The noisy box is clipped to the frame.
"""

from __future__ import annotations

import time

import numpy as np

from companion.messages import Detections, Frame
from companion.perception.base import clip_box


class OraclePerception:
    name = "oracle"

    def __init__(self, noise_px: float = 2.0, seed: int = 0):
        self.noise_px = float(noise_px)
        self._rng = np.random.default_rng(seed)

    def process(self, frame: Frame, mask_box_xywh_px: np.ndarray | None = None,
                full_search: bool = False) -> Detections:
        t0 = time.perf_counter()
        size = frame.size_wh_px
        empty = Detections.empty(frame.t_s, frame.seq, size)
        if frame.truth_box_xywh_px is None:
            return empty
        truth = np.asarray(frame.truth_box_xywh_px, np.float64)
        if clip_box(truth, size) is None:
            return empty
        noisy = truth + self._rng.normal(0.0, self.noise_px, 4) if self.noise_px > 0 else truth
        noisy[2:] = np.maximum(noisy[2:], 1.0)
        box = clip_box(noisy, size)
        if box is None:
            return empty
        mask = clip_box(mask_box_xywh_px, size) if mask_box_xywh_px is not None else None
        return Detections(t_s=frame.t_s, frame_seq=frame.seq, image_size_wh_px=size,
                          boxes_xywh_px=box[None].astype(np.float32), scores=np.ones((1,), np.float32),
                          mask_box_xywh_px=mask, latency_s=time.perf_counter() - t0)
