"""Altitude guard (companion.control.altitude): the height it reads, the bounds it sets, and
flights that stay between a floor and a ceiling whatever the image asks for."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.altitude import bound_vertical_force, height_above_ground_m, vertical_accel_bounds
from companion.frames import GRAVITY_MPS2


def test_height_prefers_the_distance_sensor_in_range():
    assert height_above_ground_m(-2.0, None) == (2.0, "local position")
    h, src = height_above_ground_m(-2.0, 1.5, tilt_rad=math.radians(20))
    assert src == "distance sensor" and h == pytest.approx(1.5 * math.cos(math.radians(20)))
    assert height_above_ground_m(-2.0, 9.0, range_max_m=8.0) == (2.0, "local position")  # out of its range
    assert height_above_ground_m(-2.0, 1.5, tilt_rad=math.radians(70))[1] == "local position"  # beam off the ground
    assert height_above_ground_m(None, None) == (None, "none")
    assert height_above_ground_m(float("nan"), float("nan")) == (None, "none")


def test_bounds_brake_before_the_limits():
    lo, hi = vertical_accel_bounds(1.0, 0.0, 0.5, 2.3, 1.0, 2.0)  # mid-band, still: room both ways
    assert lo < 0 < hi
    lo, hi = vertical_accel_bounds(2.2, 1.5, 0.5, 2.3, 1.0, 2.0)  # near the ceiling, climbing fast: brake
    assert hi < -1.0
    lo, hi = vertical_accel_bounds(2.6, 0.0, 0.5, 2.3, 1.0, 2.0)  # above it: must come down
    assert hi < 0.0
    lo, hi = vertical_accel_bounds(0.4, 0.0, 0.5, 2.3, 1.0, 2.0)  # below the floor: must climb
    assert lo > 0.0
    lo, hi = vertical_accel_bounds(1.0, 0.0, 0.99, 1.0, 1.0, 2.0)  # a band too thin: the floor wins
    assert lo <= hi


def test_force_bound_touches_only_the_vertical():
    f = np.array([1.0, -2.0, 1.3 * (GRAVITY_MPS2 + 3.0)])
    out, acted = bound_vertical_force(f, 1.3, -1.0, 1.0)
    assert acted and out[:2].tolist() == [1.0, -2.0] and out[2] == pytest.approx(1.3 * (GRAVITY_MPS2 + 1.0))
    out, acted = bound_vertical_force(f, 1.3, -1.0, 5.0)
    assert not acted and np.array_equal(out, f)


@settings(max_examples=300, deadline=None)
@given(st.floats(0.6, 2.2), st.floats(-3.0, 3.0), st.floats(-20.0, 20.0))
def test_point_mass_never_leaves_the_band(h0, v0, a_wanted):
    """Whatever acceleration is asked for, a vertical point mass under the guard (from anywhere
    inside the band at a speed braking can stop) stays within it, up to the velocity loop's lag."""
    floor, ceil, brake, k = 0.5, 2.3, 1.0, 2.0
    v0 = max(min(v0, math.sqrt(2 * brake * (ceil - h0))), -math.sqrt(2 * brake * (h0 - floor)))
    h, v, dt = h0, v0, 0.01
    for _ in range(1000):
        lo, hi = vertical_accel_bounds(h, v, floor, ceil, brake, k)
        a = min(max(a_wanted, lo), hi)
        v += a * dt
        h += v * dt
        assert floor - 0.05 < h < ceil + 0.05


def _altitudes(out):
    rows = [json.loads(x) for x in (out / "truth.jsonl").read_text().splitlines()]
    return [-r["pos"][2] for r in rows if r["kind"] == "truth" and r["mode"] == "OFFBOARD"]


@pytest.mark.slow
@pytest.mark.parametrize("elevation_deg,guard,check", [
    (-45.0, {"controller.altitude.ceiling_m": 2.2}, lambda alt: max(alt) < 2.2 + 0.1),
    (25.0, {"controller.altitude.floor_m": 1.4}, lambda alt: min(alt) > 1.4 - 0.1),
])
def test_lockstep_flight_stays_inside_a_low_ceiling_or_high_floor(tmp_path, elevation_deg, guard, check):
    """park-run with the true box, and an image setpoint that asks to fly far above (elevation
    -45 deg: 6 m over the runner at the stand-off) or below (+25 deg) the target: without the guard
    the drone climbs past 2.2 m / sinks under 1.4 m, with it it stays inside."""
    from companion.sim.drivers.fly import fly

    kw = dict(width=480, height=272, video=False, perception="oracle", echo=lambda *a: None, duration_s=8.0)
    ask = {"controller.target_elevation_deg": elevation_deg}
    free = fly(None, "park-run", 0, out_dir=tmp_path / "free", overrides={**ask, "controller.altitude.floor_m": 0.0,
                                                                           "controller.altitude.ceiling_m": 100.0}, **kw)
    held = fly(None, "park-run", 0, out_dir=tmp_path / "held", overrides={**ask, **guard}, **kw)
    assert free["engaged"] and held["engaged"] and not held["crashed"]
    assert not check(_altitudes(tmp_path / "free"))  # the image alone would leave the band
    assert check(_altitudes(tmp_path / "held"))
