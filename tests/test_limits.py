"""companion.control.limits.sanitize: finite, unit q, tilt and thrust limits, heading kept."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control.limits import limit_tilt, sanitize
from companion.frames import euler_zyx_from_quat, quat_from_euler_zyx, tilt_rad
from companion.messages import AttitudeThrust


def cmd(q, thrust):
    return AttitudeThrust(t_s=1.0, q_frd_to_ned=np.asarray(q, float), thrust_01=thrust, source="t")


def test_non_finite_is_never_sent():
    for q, th in (([np.nan, 0, 0, 0], 0.5), ([1, 0, 0, 0], math.nan), ([1, 0, 0, 0], math.inf),
                  ([0, 0, 0, 0], 0.5), ([np.inf, 0, 0, 0], 0.5)):
        assert sanitize(cmd(q, th), 0.1, 0.9, 30) is None
    assert sanitize(cmd([1, 0, 0], 0.5), 0.1, 0.9, 30) is None  # wrong shape


def test_thrust_clamped_and_q_normalised():
    out = sanitize(cmd([2.0, 0, 0, 0], 1.5), 0.1, 0.8, 30)
    assert out.thrust_01 == 0.8 and np.allclose(out.q_frd_to_ned, [1, 0, 0, 0])
    assert sanitize(cmd([1, 0, 0, 0], -0.2), 0.1, 0.8, 30).thrust_01 == 0.1
    assert sanitize(cmd([1, 0, 0, 0], 0.5), 0.1, 0.8, 30).thrust_01 == 0.5
    out = sanitize(cmd([1, 0, 0, 0], 0.5), 0.1, 0.8, 30)
    assert out.source == "t" and out.t_s == 1.0


def test_tilt_limited_keeps_heading_and_direction():
    q = quat_from_euler_zyx(math.radians(50), 0.0, math.radians(40))
    out = sanitize(cmd(q, 0.5), 0.1, 0.9, 20)
    assert math.isclose(math.degrees(tilt_rad(out.q_frd_to_ned)), 20.0, abs_tol=1e-6)
    r, p, y = euler_zyx_from_quat(out.q_frd_to_ned)
    assert r > 0 and math.isclose(math.degrees(y), 40.0, abs_tol=1.0)
    small = quat_from_euler_zyx(math.radians(5), 0, 0)
    assert np.allclose(limit_tilt(small, math.radians(20)), small)  # untouched under the limit


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=4, max_size=4), st.floats(-5, 5), st.floats(1, 60))
def test_property_output_always_safe(q, thrust, tilt_max):
    out = sanitize(cmd(q, thrust), 0.15, 0.8, tilt_max)
    if np.linalg.norm(q) < 1e-6:
        assert out is None
        return
    assert out is not None
    assert math.isclose(np.linalg.norm(out.q_frd_to_ned), 1.0, rel_tol=1e-9)
    assert 0.15 <= out.thrust_01 <= 0.8
    assert math.degrees(tilt_rad(out.q_frd_to_ned)) <= tilt_max + 1e-6
