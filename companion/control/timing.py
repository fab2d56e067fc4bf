"""Rate- and latency-aware bounds: a slow computer makes a slow, safe drone.

The image loop closes through perception: a box measured from a frame ``latency`` old, refreshed
``rate`` times a second.  Its effective delay is tau = latency + 1 / (2 rate) (the measurement's
age plus, on average, half a sample period of hold).  The profile's gains and pushes are tuned for
the paper's camera (60 Hz, one frame of latency: tau = 25 ms); a loop whose delay grows past what
its gains tolerate (``delay_tolerated_s``) loses its phase margin and oscillates, and a fast
approach covers more ground before the drone sees what it did.  So the controller measures both
online (:class:`PerceptionTiming`, from the tracker's estimates: a new ``frame_seq`` is a new
measurement, made at ``t_s - since_update_s``) and scales, by

    s = clip(delay_tolerated_s / tau, scale_min, 1),

the image PD gains (a crossover frequency ~ 1/tau keeps the phase lost to the delay fixed), the
forward push (paper mode's a-bar, stand-off's push bound) and the closing-speed bounds (stand-off's
speed_max_mps and 1 / min_time_to_contact_s).  Until two measurements have come, s = 1 (the
profile's own assumption; at 5 frames/s that is the first 0.4 s of an engagement).
Pure and synchronous: times are arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

MAX_INTERVAL_S = 1.0  # a longer gap between measurements is a loss (coasting), not the rate


def delay_scale(rate_hz: float | None, latency_s: float | None, delay_tolerated_s: float,
                scale_min: float) -> tuple[float | None, float]:
    """(tau, s): the loop's effective delay and the scale of gains, push and closing speed."""
    if rate_hz is None or latency_s is None or not (rate_hz > 0.0) or not math.isfinite(latency_s):
        return None, 1.0  # not measured yet: the profile's own assumption
    tau = max(latency_s, 0.0) + 0.5 / rate_hz
    return tau, min(1.0, max(scale_min, delay_tolerated_s / tau)) if tau > 0.0 else 1.0


@dataclass(frozen=True)
class TimingBounds:
    rate_hz: float | None  # measurements of the target per second (smoothed)
    latency_s: float | None  # frame -> controller (smoothed)
    delay_s: float | None  # tau
    scale: float  # s


class PerceptionTiming:
    """Online perception rate and latency, exponentially smoothed over ``window_s`` of time."""

    def __init__(self, delay_tolerated_s: float, scale_min: float, window_s: float):
        self.delay_tolerated_s, self.scale_min, self.window_s = float(delay_tolerated_s), float(scale_min), float(window_s)
        self.rate_hz: float | None = None
        self.latency_s: float | None = None
        self._interval_s: float | None = None
        self._seq: int | None = None
        self._frame_t: float | None = None

    def observe(self, t_s: float, frame_seq: int, frame_t_s: float) -> None:
        """A controller step at ``t_s`` on the estimate of measurement ``frame_seq`` (made at
        ``frame_t_s``): a new measurement updates the rate and latency."""
        if frame_seq == self._seq or not (math.isfinite(t_s) and math.isfinite(frame_t_s)):
            return
        self._seq = frame_seq
        lat = max(0.0, t_s - frame_t_s)
        prev, self._frame_t = self._frame_t, frame_t_s
        if prev is None:
            self.latency_s = lat if self.latency_s is None else self.latency_s
            return
        dt = frame_t_s - prev
        if not (0.0 < dt <= MAX_INTERVAL_S):
            return
        k = 1.0 - math.exp(-dt / self.window_s) if self.window_s > 0.0 else 1.0
        self._interval_s = dt if self._interval_s is None else self._interval_s + k * (dt - self._interval_s)
        self.latency_s = lat if self.latency_s is None else self.latency_s + k * (lat - self.latency_s)
        self.rate_hz = 1.0 / self._interval_s

    def bounds(self) -> TimingBounds:
        tau, s = delay_scale(self.rate_hz, self.latency_s, self.delay_tolerated_s, self.scale_min)
        return TimingBounds(self.rate_hz, self.latency_s, tau, s)


__all__ = ["delay_scale", "PerceptionTiming", "TimingBounds"]
