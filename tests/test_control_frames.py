"""The heading conversions that the controller uses (companion.frames)."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.frames import (
    quat_from_euler_zyx,
    quat_to_rot,
    rot_frd_ned_to_flu_enu,
    wrap_pi,
    yaw_enu_from_ned,
    yaw_ned_from_enu,
    yaw_of_rot,
)

ang = st.floats(-math.pi + 1e-6, math.pi - 1e-6)


def test_north_is_ninety_degrees_enu():
    assert math.isclose(yaw_enu_from_ned(0.0), math.pi / 2)  # facing North
    assert math.isclose(yaw_enu_from_ned(math.pi / 2), 0.0, abs_tol=1e-12)  # facing East


@settings(max_examples=200, deadline=None)
@given(ang, st.floats(-1.2, 1.2), st.floats(-1.2, 1.2))
def test_yaw_of_rot_agrees_across_frames(yaw_ned, roll, pitch):
    R_ned = quat_to_rot(quat_from_euler_zyx(roll, pitch, yaw_ned))
    assert math.isclose(wrap_pi(yaw_of_rot(R_ned) - yaw_ned), 0.0, abs_tol=1e-9)
    R_enu = rot_frd_ned_to_flu_enu(R_ned)
    assert math.isclose(wrap_pi(yaw_of_rot(R_enu) - yaw_enu_from_ned(yaw_ned)), 0.0, abs_tol=1e-9)
    assert math.isclose(wrap_pi(yaw_ned_from_enu(yaw_enu_from_ned(yaw_ned)) - yaw_ned), 0.0, abs_tol=1e-9)


def test_wrap_pi():
    assert np.isclose(wrap_pi(3 * math.pi / 2), -math.pi / 2)
    assert -math.pi <= wrap_pi(math.pi) < math.pi
