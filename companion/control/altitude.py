"""Altitude guard: a floor and a ceiling above the ground that no image can fly the vehicle through.

The visual law is model-free: a box that drifts up the image (a wrong box, a target on a roof)
asks for a climb, one that drifts down for a descent, without limit.  This guard bounds the
vertical acceleration the command may ask for, from the height above the ground h and the
vertical speed v (up +):

* h: the downward distance sensor, tilt-corrected (d cos tilt), while it reads inside its valid
  range; else PX4's local position, -z_ned (its origin is where the estimator started: the
  ground for a take-off from it);
* a braking-distance reference: the vehicle may approach a limit at most at the speed from which
  ``brake_accel_mps2`` stops it there, v_max = sqrt(2 a_b (ceiling - h)) (negative above the
  ceiling: back down), v_min = -sqrt(2 a_b (h - floor)); the acceleration is bounded by a velocity
  loop on those, a_up in [k (v_min - v), k (v_max - v)] (k: ``velocity_gain_per_s``), plus the
  reference's own rate along the braking curve (without it the loop lags past the limit);
* the floor wins when the two bounds cross (a band thinner than the braking can resolve).

Pure functions; :class:`~companion.control.visual_controller.VisualController` applies
:func:`bound_vertical_force` to its desired force before the tilt limit (the tilt limit keeps the
vertical part), so the bound holds in both modes, in TRACKING and COASTING.
"""

from __future__ import annotations

import math

import numpy as np

from companion.frames import GRAVITY_MPS2


def height_above_ground_m(z_ned_m: float | None, distance_bottom_m: float | None = None, tilt_rad: float = 0.0,
                          range_min_m: float = 0.0, range_max_m: float = math.inf) -> tuple[float | None, str]:
    """(h, source): the distance sensor's tilt-corrected reading while inside [range_min, range_max]
    ("distance sensor"), else -z_ned ("local position"), else (None, "none")."""
    d = distance_bottom_m
    if d is not None and math.isfinite(d) and range_min_m <= d <= range_max_m and math.isfinite(tilt_rad):
        c = math.cos(tilt_rad)
        if c > 0.5:  # beyond 60 deg the beam does not measure the height
            return d * c, "distance sensor"
    if z_ned_m is not None and math.isfinite(z_ned_m):
        return -float(z_ned_m), "local position"
    return None, "none"


def _ref_speed(gap_m: float, brake_mps2: float) -> float:
    """sqrt(2 a_b |gap|) with the gap's sign: the speed toward a limit that braking still stops."""
    return math.copysign(math.sqrt(2.0 * brake_mps2 * abs(gap_m)), gap_m)


def vertical_accel_bounds(h_m: float, v_up_mps: float, floor_m: float, ceiling_m: float, brake_mps2: float,
                          gain_per_s: float) -> tuple[float, float]:
    """(a_lo, a_hi) m/s^2, world up: the vertical acceleration that keeps h in [floor, ceiling]."""
    v_max = _ref_speed(ceiling_m - h_m, brake_mps2)
    v_min = -_ref_speed(h_m - floor_m, brake_mps2)
    hi = gain_per_s * (v_max - v_up_mps)
    lo = gain_per_s * (v_min - v_up_mps)
    # feed-forward: the reference's own rate along the path, d v_max / dt = -a_b v / v_max, so that
    # a vehicle on the braking curve follows it down to rest at the limit (a loop alone lags past it)
    if v_up_mps > 0.0 and v_max > 1e-6:
        hi -= brake_mps2 * min(v_up_mps / v_max, 1.0)
    if v_up_mps < 0.0 and v_min < -1e-6:
        lo += brake_mps2 * min(-v_up_mps / -v_min, 1.0)
    if lo > hi:  # the floor wins
        hi = lo
    return lo, hi


def bound_vertical_force(f_d_enu: np.ndarray, mass_kg: float, a_lo: float, a_hi: float) -> tuple[np.ndarray, bool]:
    """f_d with its vertical part m (g + a_up) bounded to a_up in [a_lo, a_hi]; and whether it acted."""
    f = np.array(f_d_enu, dtype=float)
    a_up = f[2] / mass_kg - GRAVITY_MPS2
    a_b = min(max(a_up, a_lo), a_hi)
    if a_b == a_up:
        return f, False
    f[2] = mass_kg * (GRAVITY_MPS2 + a_b)
    return f, True


__all__ = ["height_above_ground_m", "vertical_accel_bounds", "bound_vertical_force"]
