"""Every conversion in companion.frames: ENU<->NED, FLU<->FRD, quaternions, Euler, camera model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import frames as F

angles = st.floats(-math.pi, math.pi, allow_nan=False)
small = st.floats(-1.4, 1.4, allow_nan=False)  # away from pitch gimbal lock


def rand_quat(rng):
    q = rng.normal(size=4)
    return F.quat_normalize(q)


def test_enu_ned_and_flu_frd_axes():
    assert np.allclose(F.enu_to_ned([1, 0, 0]), [0, 1, 0])  # East -> y of NED
    assert np.allclose(F.enu_to_ned([0, 1, 0]), [1, 0, 0])  # North -> x of NED
    assert np.allclose(F.enu_to_ned([0, 0, 1]), [0, 0, -1])  # Up -> -Down
    assert np.allclose(F.flu_to_frd([0, 1, 0]), [0, -1, 0])  # Left -> -Right
    assert np.allclose(F.flu_to_frd([0, 0, 1]), [0, 0, -1])
    v = np.array([1.5, -2.0, 3.0])
    assert np.allclose(F.ned_to_enu(F.enu_to_ned(v)), v)
    assert np.allclose(F.frd_to_flu(F.flu_to_frd(v)), v)
    for M in (F.M_ENU_NED, F.M_FLU_FRD):  # proper maps are their own inverse
        assert np.allclose(M @ M, np.eye(3))


def test_rotation_frame_change_round_trip_and_meaning():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = F.quat_to_rot(rand_quat(rng))
        R_px4 = F.rot_flu_enu_to_frd_ned(R)
        assert np.allclose(F.rot_frd_ned_to_flu_enu(R_px4), R)
        assert np.allclose(R_px4.T @ R_px4, np.eye(3)) and np.isclose(np.linalg.det(R_px4), 1.0)
        # the same physical vector, expressed either way
        v_flu = rng.normal(size=3)
        assert np.allclose(F.enu_to_ned(R @ v_flu), R_px4 @ F.flu_to_frd(v_flu))
    # identity in ENU/FLU (nose East) is yaw = +90 deg in NED/FRD
    R_px4 = F.rot_flu_enu_to_frd_ned(np.eye(3))
    assert math.isclose(F.euler_zyx_from_quat(F.rot_to_quat(R_px4))[2], math.pi / 2, abs_tol=1e-9)


def test_quat_normalize_canonical_and_errors():
    q = F.quat_normalize([-2.0, 0, 0, 0])
    assert np.allclose(q, [1, 0, 0, 0])
    for bad in ([0, 0, 0, 0], [np.nan, 1, 0, 0], [np.inf, 0, 0, 0]):
        with pytest.raises(ValueError):
            F.quat_normalize(bad)


def test_quat_mul_conj_rot_consistency():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a, b = rand_quat(rng), rand_quat(rng)
        assert np.allclose(F.quat_to_rot(F.quat_mul(a, b)), F.quat_to_rot(a) @ F.quat_to_rot(b))
        assert np.allclose(F.quat_mul(a, F.quat_conj(a)), [1, 0, 0, 0])
        assert np.allclose(F.quat_to_rot(F.quat_conj(a)), F.quat_to_rot(a).T)


def test_rot_quat_round_trip_all_branches():
    rng = np.random.default_rng(2)
    qs = [rand_quat(rng) for _ in range(200)]
    # Shepperd's four branches: near-identity, and 180 deg about each axis
    qs += [np.array([1.0, 0, 0, 0]), np.array([0.0, 1, 0, 0]), np.array([0.0, 0, 1, 0]), np.array([0.0, 0, 0, 1])]
    for q in qs:
        q2 = F.rot_to_quat(F.quat_to_rot(q))
        assert np.isclose(abs(np.dot(q2, q)), 1.0, atol=1e-9)  # same rotation (q ~ -q)
        assert q2[0] >= 0


def test_wxyz_xyzw_round_trip():
    q = np.array([0.1, 0.2, 0.3, 0.9])
    assert np.allclose(F.quat_wxyz_from_xyzw(F.quat_xyzw_from_wxyz(q)), q)
    assert np.allclose(F.quat_xyzw_from_wxyz([1, 2, 3, 4]), [2, 3, 4, 1])


@settings(max_examples=200, deadline=None)
@given(angles, small, angles)
def test_euler_round_trip(roll, pitch, yaw):
    q = F.quat_from_euler_zyx(roll, pitch, yaw)
    assert math.isclose(np.linalg.norm(q), 1.0, rel_tol=1e-12)
    r2, p2, y2 = F.euler_zyx_from_quat(q)
    assert math.isclose(F.wrap_pi(r2 - roll), 0.0, abs_tol=1e-9)
    assert math.isclose(p2, pitch, abs_tol=1e-9)
    assert math.isclose(F.wrap_pi(y2 - yaw), 0.0, abs_tol=1e-9)


def test_euler_conventions_px4():
    # positive pitch = nose up in FRD: the body x axis points to -z (up) in NED
    R = F.quat_to_rot(F.quat_from_euler_zyx(0, math.radians(10), 0))
    assert R[2, 0] < 0
    # positive roll = right wing down: body y gets a +z (down) component
    R = F.quat_to_rot(F.quat_from_euler_zyx(math.radians(10), 0, 0))
    assert R[2, 1] > 0
    # positive yaw = nose toward East
    R = F.quat_to_rot(F.quat_from_euler_zyx(0, 0, math.radians(90)))
    assert np.allclose(R[:, 0], [0, 1, 0])


def test_tilt_and_rot_y():
    assert math.isclose(F.tilt_rad(np.array([1.0, 0, 0, 0])), 0.0, abs_tol=1e-12)
    q = F.quat_from_euler_zyx(math.radians(20), 0, math.radians(123))
    assert math.isclose(math.degrees(F.tilt_rad(q)), 20.0, abs_tol=1e-9)
    assert np.allclose(F.rot_y(math.pi / 2) @ [1, 0, 0], [0, 0, -1])


def test_camera_mount_and_projection():
    cam = F.PinholeCamera(500, 400, 320, 240, 640, 480)
    # optical axis = body forward; cam x = body right; cam y = body down
    assert np.allclose(cam.R_cam_to_frd @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(cam.R_cam_to_frd @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(cam.R_cam_to_frd @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(cam.K, [[500, 0, 320], [0, 400, 240], [0, 0, 1]])
    uv = cam.project_cam([[0, 0, 5], [1, -1, 2], [0, 0, -1]])
    assert np.allclose(uv[0], [320, 240]) and np.allclose(uv[1], [570, 40]) and np.all(np.isnan(uv[2]))
    # a point 10 m ahead and 1 m to the right (NED, level, heading North) lands right of centre
    uv = cam.project_ned([[10, 1, 0]], np.zeros(3), np.eye(3))
    assert uv[0, 0] > 320 and math.isclose(uv[0, 1], 240)
    # mount pitched up 30 deg: a point straight ahead appears below the centre
    up = F.PinholeCamera(500, 500, 320, 240, 640, 480, mount_pitch_deg=30.0)
    assert np.allclose(up.R_cam_to_frd @ [0, 0, 1], [math.cos(math.radians(30)), 0, -math.sin(math.radians(30))])
    assert up.project_ned([[10, 0, 0]], np.zeros(3), np.eye(3))[0, 1] > 240
    x, y = cam.normalized(570, 40)
    assert math.isclose(float(x), 0.5) and math.isclose(float(y), -0.5)
    assert math.isclose(cam.vertical_fov_rad(), 2 * math.atan(240 / 400))
    assert math.isclose(cam.horizontal_fov_rad(), 2 * math.atan(320 / 500))


def test_camera_from_config():
    from companion.config import load_profile

    c = load_profile("indoor").camera
    cam = F.PinholeCamera.from_config(c)
    assert (cam.width_px, cam.height_px) == (c.width_px, c.height_px) and cam.fx_px == c.fx_px


def test_rotation_flow_matches_finite_difference():
    """The interaction matrix's rotational part vs re-projecting a far point after a small rotation."""
    cam = F.PinholeCamera(520, 520, 480, 272, 960, 544)
    rng = np.random.default_rng(3)
    dt = 1e-5
    for _ in range(20):
        u, v = rng.uniform(100, 860), rng.uniform(50, 490)
        w_frd = rng.normal(scale=0.5, size=3)
        w_cam = cam.gyro_frd_to_cam(w_frd)
        assert np.allclose(cam.R_cam_to_frd @ w_cam, w_frd)
        x, y = cam.normalized(u, v)
        p = np.array([float(x), float(y), 1.0]) * 50.0  # a point on the ray, in the cam frame
        # the camera rotates by w dt: the point's coordinates rotate by -w dt
        th = w_cam * dt
        Rc = F.quat_to_rot(F.quat_normalize(np.array([1.0, *(0.5 * th)])))
        p2 = Rc.T @ p
        uv2 = cam.project_cam(p2)[0]
        du, dv = cam.rotation_flow_pxps(u, v, w_cam)
        assert np.allclose([(uv2[0] - u) / dt, (uv2[1] - v) / dt], [du, dv], rtol=1e-3, atol=1e-2)


def test_heading_helpers():
    assert math.isclose(F.wrap_pi(3 * math.pi), math.pi, abs_tol=1e-9) or math.isclose(F.wrap_pi(3 * math.pi), -math.pi, abs_tol=1e-9)
    R = F.quat_to_rot(F.quat_from_euler_zyx(0.1, 0.2, 0.7))
    assert math.isclose(F.yaw_of_rot(R), 0.7, abs_tol=1e-9)
    for y in (-2.0, 0.0, 0.5, 3.0):
        assert math.isclose(F.wrap_pi(F.yaw_ned_from_enu(F.yaw_enu_from_ned(y)) - y), 0.0, abs_tol=1e-12)
    assert math.isclose(F.yaw_enu_from_ned(0.0), math.pi / 2)  # facing North
