"""Beyond the paper: the colour identity layer, an independent check that the box is the target
(issue 13, "honest state").

The correlation filter's peak-to-sidelobe ratio says that *something* filter-like is at the peak,
not *which* object: a second walker is confirmed at PSR 17 (person9), an alpaca beside the target
(Animal3) at 20.  The layers that follow the target (filter, template, proposals) drift together,
so their agreement cannot tell either.  The target's colours as selected can: this layer keeps the
hue-saturation histogram of the start box (the user's choice: a fixed reference that cannot drift
with the track) and, per frame, the Bhattacharyya coefficient of the chosen box's histogram with
it.  The coefficient varies with the target and the scene (0.5 - 0.9 on the development set on the
target), so it is judged against its own running level: the box agrees when its coefficient is at
least ``ratio_min`` times the mean over the frames tracked so far.  The level learns only from
frames reported TRACKING.

The histogram is taken from the box's inner part (``SHRINK`` of each side left out: the loose
proposals carry background at their borders) sampled on a grid of at most ``SAMPLES`` x
``SAMPLES`` pixels, so a check costs ~0.1 ms whatever the box size (it runs under the tracker's
state lock).
"""

from __future__ import annotations

import cv2
import numpy as np

from companion.tracking.scoring import box_or_none

BINS = (16, 8)  # hue x saturation (value left out: illumination changes it more than identity)
SHRINK = 0.15  # share of the box's width / height left out at each side
SAMPLES = 48  # at most this many pixels per side enter the histogram
LEVEL_RATE = 0.05  # running level <- (1 - rate) level + rate coefficient, per tracked frame


def colour_hist(image_bgr, box_xywh) -> np.ndarray | None:
    """Normalised hue-saturation histogram of the box's inner part, or None (no pixels / bad box)."""
    b = box_or_none(box_xywh)
    if image_bgr is None or b is None:
        return None
    H, W = image_bgr.shape[:2]
    x0, y0 = int(max(0.0, b[0] + SHRINK * b[2])), int(max(0.0, b[1] + SHRINK * b[3]))
    x1, y1 = int(min(W, b[0] + (1 - SHRINK) * b[2])), int(min(H, b[1] + (1 - SHRINK) * b[3]))
    if x1 - x0 < 2 or y1 - y0 < 2 or image_bgr.ndim != 3:
        return None
    sx, sy = max(1, (x1 - x0) // SAMPLES), max(1, (y1 - y0) // SAMPLES)
    crop = np.ascontiguousarray(image_bgr[y0:y1:sy, x0:x1:sx])
    hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
    h = cv2.calcHist([hsv], [0, 1], None, list(BINS), [0, 180, 0, 256]).ravel()
    s = float(h.sum())
    return h / s if s > 0 else None


def similarity(a: np.ndarray, b: np.ndarray) -> float:
    """Bhattacharyya coefficient of two normalised histograms (1 = same, 0 = disjoint)."""
    return float(np.sum(np.sqrt(np.asarray(a, float) * np.asarray(b, float))))


class ColourIdentity:
    """``ColourIdentity(ratio_min)``: ``start(image, box)``, ``check(image, box) -> (agrees, coeff)``,
    ``learn(coeff)`` (a frame reported TRACKING).  Without a model (no image at the start) every
    box agrees."""

    def __init__(self, ratio_min: float):
        self.ratio_min = float(ratio_min)
        self.model: np.ndarray | None = None
        self.level: float | None = None

    def reset(self) -> None:
        self.model = None
        self.level = None

    def start(self, image_bgr, box) -> None:
        self.model = colour_hist(image_bgr, box)
        self.level = None

    def check(self, image_bgr, box) -> tuple[bool, float | None]:
        if self.model is None:
            return True, None
        h = colour_hist(image_bgr, box)
        if h is None:
            return True, None  # no pixels to judge (box outside the image): no evidence either way
        c = similarity(self.model, h)
        return (self.level is None or c >= self.ratio_min * self.level), c

    def learn(self, coeff: float | None) -> None:
        if coeff is None or not np.isfinite(coeff):
            return
        self.level = coeff if self.level is None else (1 - LEVEL_RATE) * self.level + LEVEL_RATE * coeff
