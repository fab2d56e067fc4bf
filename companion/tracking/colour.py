"""Beyond the paper: the colour identity layer, an independent check that the box is the target
(issue 13, "honest state").

The correlation filter's peak-to-sidelobe ratio says that *something* filter-like is at the peak,
not *which* object: a second walker is confirmed at PSR 17 (person9), an alpaca beside the target
(Animal3) at 20.  The layers that follow the target (filter, template, proposals) drift together,
so their agreement cannot tell either.  The target's colours as selected can: this layer keeps a
fixed reference histogram of the target (taken at the start: it cannot drift with the track) and,
per frame, the Bhattacharyya coefficient of the chosen box's hue-saturation histogram with it.

The reference is discriminative (the object-vs-surround colour model of DAT, Possegger et al., "In
defense of color-based model-free tracking", CVPR 2015).  A start box is rarely the target alone: a
click start's box is looser or offset, a thin target's box is half background.  With ``n_O(b)`` the
start box's pixel count in colour bin ``b`` and ``n_S(b)`` the count in a ring ``RING`` box sides
wide around it, ``w(b) = n_O(b) / (n_O(b) + n_S(b))`` is the probability that a start-frame pixel of
colour ``b`` near the target belongs to the box (DAT's object likelihood, the regions' sizes as the
prior): ~1 for the target's own colours, low for the background's, which fill the ring too.  The
reference is the box's histogram weighted by it, ``T(b) ~ n_O(b) w(b)``: an estimate of the target's
own histogram with the shared background discounted, so the check neither accepts a box of
background or a neighbour for the background it shares with the start box, nor vetoes the target
because its box's background changed (water behind a wakeboarder, a street behind a walker).
On the 11 development sequences (``companion eval --init box`` / ``--init click``, each alone in
its run, at cb6b2ee) against the plain start-box histogram with a running level: success AUC
0.438 -> 0.459 (box start) and 0.365 -> 0.432 (click start), false_tracking 0.003 -> 0.000 and
0.023 -> 0.021 (person9 0.12 -> 0.42 and 0.09 -> 0.58, car16_1 click 0.19 -> 0.36; Animal3
box start 0.33 -> 0.23).

The coefficient varies with the target and the scene (0.5 - 0.9 on the development set on the
target), so it is judged against its own level: the box agrees when its coefficient is at least
``ratio_min`` times the mean over the frames tracked so far.  The level learns only from frames
reported TRACKING, and it is the mean over all of them, not a running (exponential) mean: a
look-alike that passes barely, frame after frame (a neighbour of the target's colours), would walk
a running mean down to its own level within a few dozen frames and be confirmed from then on
(Animal3: the level fell from 0.81 to 0.52 over 150 frames on the neighbour alpaca); over all
tracked frames the target's own frames keep their weight.

A checked box's histogram is taken from its inner part (``SHRINK`` of each side left out: the loose
proposals carry background at their borders) sampled on a grid of at most ``SAMPLES`` x
``SAMPLES`` pixels, so a check costs ~0.1 ms whatever the box size (it runs under the tracker's
state lock); the reference (once per target) on a grid of the same step over box and ring.
"""

from __future__ import annotations

import cv2
import numpy as np

from companion.tracking.scoring import box_or_none

BINS = (16, 8)  # hue x saturation (value left out: illumination changes it more than identity)
SHRINK = 0.15  # share of the box's width / height left out at each side
SAMPLES = 48  # at most this many pixels per side enter the histogram
RING = 0.5  # surround ring width of the reference, in box sides (each side); see the docstring


def _bins(image_bgr, x0: int, y0: int, x1: int, y1: int, step: int) -> np.ndarray:
    """Flat hue-saturation bin index of the pixels of [x0, x1) x [y0, y1) on a grid of ``step``."""
    crop = np.ascontiguousarray(image_bgr[y0:y1:step, x0:x1:step])
    hsv = cv2.cvtColor(crop, cv2.COLOR_BGR2HSV)
    # the bins of cv2.calcHist over [0, 180) x [0, 256)
    return (hsv[..., 0].astype(np.int64) * BINS[0] // 180) * BINS[1] + hsv[..., 1].astype(np.int64) * BINS[1] // 256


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


def object_model(image_bgr, box_xywh) -> np.ndarray | None:
    """The discriminative reference: the box's histogram weighted by each colour's object
    likelihood against the surround ring (module docstring), normalised; None (no pixels / bad
    box).  Where the ring lies outside the image it has fewer pixels: its colours weigh less."""
    b = box_or_none(box_xywh)
    if image_bgr is None or b is None or image_bgr.ndim != 3:
        return None
    H, W = image_bgr.shape[:2]
    x, y, w, h = b
    X0, Y0 = int(max(0.0, x - RING * w)), int(max(0.0, y - RING * h))
    X1, Y1 = int(min(W, np.ceil(x + (1 + RING) * w))), int(min(H, np.ceil(y + (1 + RING) * h)))
    if X1 - X0 < 2 or Y1 - Y0 < 2:
        return None
    step = max(1, int(max(w, h)) // SAMPLES)
    idx = _bins(image_bgr, X0, Y0, X1, Y1, step)
    px = X0 + step * np.arange(idx.shape[1])[None, :]
    py = Y0 + step * np.arange(idx.shape[0])[:, None]
    inside = (px >= x) & (px < x + w) & (py >= y) & (py < y + h)
    nb = BINS[0] * BINS[1]
    n_o = np.bincount(idx[inside], minlength=nb).astype(np.float64)
    n_s = np.bincount(idx[~inside], minlength=nb).astype(np.float64)
    if not n_o.sum() > 0:
        return None
    t = n_o * n_o / np.maximum(n_o + n_s, 1.0)  # n_O * w; 0 where the box has no pixel of the colour
    return t / t.sum()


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
        self.n_learnt = 0  # tracked frames in the level

    def reset(self) -> None:
        self.model = None
        self.level = None
        self.n_learnt = 0

    def start(self, image_bgr, box) -> None:
        self.model = object_model(image_bgr, box)
        self.level = None
        self.n_learnt = 0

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
        self.n_learnt += 1
        self.level = coeff if self.level is None else self.level + (coeff - self.level) / self.n_learnt
