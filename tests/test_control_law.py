"""The control law's pure functions (companion.control.law): frames, signs, orthonormality."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.control import law
from companion.frames import (
    GRAVITY_MPS2,
    PinholeCamera,
    quat_from_euler_zyx,
    quat_to_rot,
    rot_frd_ned_to_flu_enu,
    wrap_pi,
    yaw_enu_from_ned,
    yaw_of_rot,
)

CAM = PinholeCamera(520.0, 520.0, 480.0, 272.0, 960, 544)
ang = st.floats(-math.pi + 1e-6, math.pi - 1e-6)
tilt = st.floats(-1.0, 1.0)


def test_setpoint_moves_up_when_nose_down():
    s_x, s_y = law.pitch_compensated_setpoint(CAM, math.radians(-10))
    assert s_x == CAM.cx_px and s_y < CAM.cy_px
    assert math.isclose(s_y, 272.0 - 520.0 * math.tan(math.radians(10)))


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.5, 0.5), ang)
def test_target_on_the_horizon_gives_no_vertical_error(theta_frd, yaw_ned):
    """Pitched by theta (nose down < 0), a far target at the camera's height projects at s_y."""
    R = quat_to_rot(quat_from_euler_zyx(0.0, theta_frd, yaw_ned))
    target = np.array([1000 * math.cos(yaw_ned), 1000 * math.sin(yaw_ned), 0.0])  # straight ahead, level
    uv = CAM.project_ned(target, np.zeros(3), R)[0]
    e_w, e_h = law.image_errors(law.pitch_compensated_setpoint(CAM, theta_frd), uv)
    assert abs(e_h) < 1e-6 and abs(e_w) < 1e-6


def test_error_signs():
    e_w, e_h = law.image_errors((480, 272), np.array([300.0, 100.0]))  # left and above
    assert e_w > 0 and e_h > 0


def test_hover_force_and_thrust():
    f = law.desired_force(1.3, np.eye(3), np.zeros(3))
    assert np.allclose(f, [0, 0, 1.3 * GRAVITY_MPS2])
    tau = law.thrust_along_body_z(f, np.eye(3))
    assert math.isclose(law.normalized_thrust(tau, 1.3, 0.5, 0.1, 0.9), 0.5)


@settings(max_examples=300, deadline=None)
@given(st.floats(-30, 30), st.floats(-30, 30), st.floats(0.5, 40), ang)
def test_R_d_orthonormal_with_heading(fx, fy, fz, psi_d):
    R_d = law.desired_rotation(np.array([fx, fy, fz]), psi_d)
    assert np.allclose(R_d.T @ R_d, np.eye(3), atol=1e-9)
    assert math.isclose(np.linalg.det(R_d), 1.0, abs_tol=1e-9)
    assert np.allclose(R_d[:, 2], np.array([fx, fy, fz]) / math.sqrt(fx * fx + fy * fy + fz * fz))
    assert abs(wrap_pi(yaw_of_rot(R_d) - psi_d)) < 1e-7  # ZYX heading, as PX4 reports it


@settings(max_examples=100, deadline=None)
@given(st.floats(-30, 30), st.floats(-30, 30), st.floats(0.5, 40), ang)
def test_px4_attitude_is_the_same_rotation(fx, fy, fz, psi_d):
    R_d = law.desired_rotation(np.array([fx, fy, fz]), psi_d)
    q = law.px4_attitude(R_d)
    assert math.isclose(np.linalg.norm(q), 1.0)
    assert np.allclose(rot_frd_ned_to_flu_enu(quat_to_rot(q)), R_d, atol=1e-9)


def test_x_c_construction_drifts_heading_when_tilted():
    """Why law.desired_rotation uses PX4's y_c form rather than method.md's x_c form.

    Hold a tilted attitude (forward push + a sideways correction) with zero yaw error: psi_d = psi.
    The y_c form commands exactly the current heading; the x_c form commands another ZYX heading,
    which PX4's attitude loop turns into a yaw rate every step (a spurious turn)."""
    R = rot_frd_ned_to_flu_enu(quat_to_rot(quat_from_euler_zyx(math.radians(12), math.radians(-25), 0.4)))
    psi = yaw_of_rot(R)
    f_d = law.desired_force(1.3, R, np.array([5.0, 2.0, 0.0]))
    ours = law.desired_rotation(f_d, psi)
    theirs = law.desired_rotation_x_c(f_d, psi)
    assert abs(wrap_pi(yaw_of_rot(ours) - psi)) < 1e-9
    assert abs(wrap_pi(yaw_of_rot(theirs) - psi)) > math.radians(2)
    # both are proper rotations with the same thrust axis
    assert np.allclose(theirs[:, 2], ours[:, 2]) and math.isclose(np.linalg.det(theirs), 1.0)


def test_yaw_left_for_target_left():
    psi_d = law.desired_yaw(0.3, 100.0, 0.0, law.Gains(), 0.01)
    assert psi_d > 0.3  # ENU: counter-clockwise = left
    assert yaw_enu_from_ned(0.0) > yaw_enu_from_ned(0.1)  # ... = heading decrease in NED
    capped = law.desired_yaw(0.0, 1e6, 0.0, law.Gains(), 0.01, max_offset_rad=0.2)
    assert math.isclose(capped, 0.2)


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(0.05, 1.0))
def test_force_tilt_limit(fx, fy, fz, tilt_max):
    f = law.limit_force_tilt(np.array([fx, fy, fz]), tilt_max, mass_kg=1.3)
    assert f[2] > 0
    assert math.atan2(math.hypot(f[0], f[1]), f[2]) <= tilt_max + 1e-9


def test_derivative_and_filter():
    assert law.filtered_derivative(0.0, 1.0, 0.0, 0.1, 0.0) == 10.0
    assert 0 < law.filtered_derivative(0.0, 1.0, 0.0, 0.01, 0.05) < 100.0
    assert law.filtered_derivative(0.0, 1.0, 3.0, 0.0, 0.05) == 3.0  # no time passed: keep
    a = 0.0
    for _ in range(50):
        a = law.complementary_filter(a, 5.0, 0.15)
    assert math.isclose(a, 5.0)
    assert math.isclose(law.complementary_filter(0.0, 5.0, 0.15), 0.85 * 5.0)


def test_level_force_keeps_altitude_decoupled_from_the_push():
    """Stand-off mode's force: a forward push at any pitch never asks for less lift than m g."""
    R = rot_frd_ned_to_flu_enu(quat_to_rot(quat_from_euler_zyx(0.0, math.radians(-25), 0.3)))
    psi = yaw_of_rot(R)
    a = np.array([5.0, 0.0, 0.0])
    paper = law.desired_force(1.3, R, a)
    level = law.desired_force_level(1.3, psi, a)
    assert paper[2] < 1.3 * GRAVITY_MPS2 - 2.0  # the paper's R a pushes down when nose-down
    assert math.isclose(level[2], 1.3 * GRAVITY_MPS2)
    assert math.isclose(math.atan2(level[1], level[0]), psi)  # along the heading
    left = law.desired_force_level(1.3, psi, np.array([0.0, 1.0, 0.0]))
    assert math.isclose(math.atan2(left[1], left[0]), psi + math.pi / 2)
