"""Range readings of a target beyond its box's height (the stand-off regulator's, :mod:`standoff`)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

# the motion range (MotionRange): a slope this many standard errors below zero, from at least this
# many boxes; ranges below D_MIN (contact extrapolated) are read as D_MIN
MOTION_RANGE_T = 3.0
MOTION_RANGE_MIN_SAMPLES = 30
MOTION_RANGE_D_MIN_M = 0.1


class MotionRange:
    """The range to a static target from our own travel and its box's height, whatever part of it the
    box holds: h = f_y H_part / d and d = d0 - s (s: the distance we flew towards it), so 1/h is a
    line in s; its least-squares fit over the last ``window_s`` gives d = (1/h at s now) / (-slope).
    A slope not MOTION_RANGE_T standard errors below zero (still, or the box not growing with our
    travel: the target moves with us) gives no reading (nan).  A target coming at us reads closer
    (backing off is then right), one moving away farther (the other readings decide)."""

    def __init__(self, window_s: float):
        self.window_s = float(window_s)
        self.reset()

    def reset(self) -> None:
        self.samples: deque = deque()  # (t_s, s_m, 1 / h_px)
        self._fit: tuple[float, float, float] | None = None

    def add(self, t_s: float, s_m: float, h_px: float) -> None:
        if h_px > 0.0 and math.isfinite(h_px) and math.isfinite(s_m):
            self.samples.append((t_s, s_m, 1.0 / h_px))
        while self.samples and self.samples[0][0] < t_s - self.window_s:
            self.samples.popleft()
        self._fit = self._line()

    def _line(self) -> tuple[float, float, float] | None:
        """(mean s, mean 1/h, slope) of the window's least-squares line; None: no significant slope."""
        n = len(self.samples)
        if n < MOTION_RANGE_MIN_SAMPLES:
            return None
        a = np.asarray(self.samples, dtype=float)
        x, y = a[:, 1], a[:, 2]
        xm, ym = float(x.mean()), float(y.mean())
        sxx = float(((x - xm) ** 2).sum())
        if not sxx > 0.0:
            return None
        slope = float(((x - xm) * (y - ym)).sum()) / sxx
        resid = y - (ym + slope * (x - xm))
        se = math.sqrt(float((resid**2).sum()) / (n - 2) / sxx)
        return (xm, ym, slope) if slope < -MOTION_RANGE_T * se else None

    def range_m(self, s_now_m: float) -> float:
        if self._fit is None:
            return math.nan
        xm, ym, slope = self._fit
        return max((ym + slope * (s_now_m - xm)) / -slope, MOTION_RANGE_D_MIN_M)


class CarriedRange:
    """The range to a static target from its earlier readings: one taken at travel s_k (the distance
    flown towards the target) is d_k - (s - s_k) at travel s, so every reading carried forward by
    our travel since is a reading now, and the closest of them, D - s with D = min over time of
    the readings' d + s, brakes.  Each d + s is the median over the last ``window_s`` (readings
    spanning at least half of it), so that a box bottom off for a moment (an outlier) is not kept for the
    rest of the flight.  It keeps ranging when the box no longer can (a part of the target, its
    scale frozen: corridor seed 8 flew into the bin on readings that all said "far")."""

    def __init__(self, window_s: float):
        self.window_s = float(window_s)
        self.reset()

    def reset(self) -> None:
        self.samples: deque = deque()  # (t_s, d_m + s_m)
        self.d_plus_s_min_m = math.inf

    @property
    def ready(self) -> bool:
        return math.isfinite(self.d_plus_s_min_m)

    def add(self, t_s: float, s_m: float, d_m: float) -> None:
        if not (math.isfinite(d_m) and d_m > 0.0 and math.isfinite(s_m)):
            return
        self.samples.append((t_s, d_m + s_m))
        while self.samples and self.samples[0][0] < t_s - self.window_s:
            self.samples.popleft()
        if t_s - self.samples[0][0] >= 0.5 * self.window_s:
            self.d_plus_s_min_m = min(self.d_plus_s_min_m, float(np.median([x for _, x in self.samples])))

    def range_m(self, s_now_m: float) -> float:
        if not self.ready:
            return math.nan
        return max(self.d_plus_s_min_m - s_now_m, MOTION_RANGE_D_MIN_M)
