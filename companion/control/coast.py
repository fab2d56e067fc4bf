"""While COASTING, no advance past the stand-off from the last range reading (beyond the paper).

COASTING flies on the EKF's prediction of the box: no new measurement says how far the target is
or whether something now stands between it and us (the occluder that hides it does: occlusion
seed 1 hid the walker behind a 1.9 m hedge and the drone, closing at 3 m/s, coasted into the
hedge at 1.8 m).  The faded push of :mod:`visual_controller` fades only what we command, not the
speed we already have: a quadrotor's drag barely slows it in the 2 s a coast lasts.

So the forward push is bounded such that the distance flown along the last line of sight since
the last TRACKING step, s, stays within the gap the last range reading left to the stand-off,
g = max(d_last - d*, 0) - s: never nearer to where the target was than the stand-off, wherever
it went.  The bound is a braking curve on one axis, as the altitude guard's
(:mod:`companion.control.altitude`): the speed towards the target may be at most
v_ref = sqrt(2 a_b g) (``brake_accel_mps2``; at g <= 0: zero -- brake, never back off blind), and
the push at most k (v_ref - v).
v: PX4's velocity along the line of sight, else the regulator's box-free speed model.
"""

from __future__ import annotations

import math

import numpy as np

# the speed loop's gain on the braking curve (1/s): a 0.25 s time constant, a few times the push's
# own lag (the complementary filter and PX4's attitude loop, ~0.1 s).  No feed-forward of the
# curve's rate: at the gap it is the full a_b for any speed, and with that lag the stop overshot
# into a reverse (occlusion seed 0 backed 0.7 m off a walker it was not closing on)
COAST_SPEED_GAIN_PER_S = 4.0


def advance_accel_bound(gap_m: float, v_mps: float, brake_mps2: float, gain_per_s: float = COAST_SPEED_GAIN_PER_S) -> float:
    """The largest acceleration (m/s^2, + towards the target) of a speed loop on the braking curve
    v_ref = sqrt(2 a_b max(gap, 0)) (``brake_mps2`` = a_b; ``v_mps`` + towards): at or past the
    gap it brakes to rest, and it never asks to back off while we are not advancing."""
    return gain_per_s * (math.sqrt(2.0 * brake_mps2 * max(gap_m, 0.0)) - v_mps)


class CoastAdvance:
    """The bound's memory: the last TRACKING step's range and line of sight, the travel since."""

    def __init__(self, brake_accel_mps2: float):
        self.brake_accel_mps2 = float(brake_accel_mps2)
        self.reset()

    def reset(self) -> None:
        self.allowed_m: float | None = None  # d_last - d* (>= 0) at the last TRACKING step
        self.los_ned: np.ndarray | None = None  # horizontal unit vector towards the target then
        self.travel_m = 0.0  # flown along it since
        self._t: float | None = None
        self._v: float | None = None

    def tracked(self, range_m: float, standoff_m: float, ray_ned: np.ndarray) -> None:
        """A TRACKING step: the closest range reading (m), the stand-off (m), the ray to the box."""
        n = math.hypot(float(ray_ned[0]), float(ray_ned[1]))
        if not (math.isfinite(range_m) and math.isfinite(standoff_m) and n > 1e-9):
            self.reset()
            return
        self.allowed_m = max(range_m - standoff_m, 0.0)
        self.los_ned = np.array([float(ray_ned[0]) / n, float(ray_ned[1]) / n])
        self.travel_m, self._t, self._v = 0.0, None, None

    def speed_mps(self, vx_ned_mps: float | None, vy_ned_mps: float | None, v_model_mps: float) -> float:
        """Our speed towards the last line of sight: PX4's velocity, else the speed model."""
        if (self.los_ned is not None and vx_ned_mps is not None and vy_ned_mps is not None
                and math.isfinite(vx_ned_mps) and math.isfinite(vy_ned_mps)):
            return float(self.los_ned[0] * vx_ned_mps + self.los_ned[1] * vy_ned_mps)
        return float(v_model_mps)

    def bound(self, t_s: float, v_mps: float) -> float:
        """The push bound (m/s^2) at t_s of a coast, with ``v_mps`` our speed towards the target;
        +inf without a range from the last TRACKING step (nothing to bound by)."""
        if self.allowed_m is None or not math.isfinite(v_mps):
            return math.inf
        if self._t is not None and self._v is not None and t_s > self._t:
            self.travel_m += (t_s - self._t) * 0.5 * (self._v + v_mps)  # trapezoid
        self._t, self._v = t_s, v_mps
        return advance_accel_bound(self.allowed_m - self.travel_m, v_mps, self.brake_accel_mps2)
