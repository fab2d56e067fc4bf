"""The box EKF: process-model Jacobian (numerical) and gyro compensation against the pinhole model."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.config import EkfConfig
from companion.frames import PinholeCamera
from companion.tracking.ekf import BoxEkf, process_model


@pytest.fixture
def cam():
    return PinholeCamera(600.0, 580.0, 480.0, 272.0, 960, 544, mount_pitch_deg=10.0)


@pytest.mark.parametrize("omega", [(0.0, 0.0, 0.0), (0.3, -0.2, 0.5), (-0.4, 0.1, -0.2)])
def test_jacobian_matches_finite_differences(cam, omega):
    x = np.array([700.0, 100.0, 40.0, 80.0, 12.0, -7.0])
    w = cam.gyro_frd_to_cam(np.array(omega))
    dt = 0.01
    _, F = process_model(x, dt, w, cam)
    num = np.zeros((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1e-4
        num[:, j] = (process_model(x + e, dt, w, cam)[0] - process_model(x - e, dt, w, cam)[0]) / 2e-4
    np.testing.assert_allclose(F, num, atol=1e-8)


def _truth_centre(cam, centre0, omega_frd, t):
    """Where a static far point first seen at centre0 appears after rotating at omega_frd for t."""
    w_cam = cam.gyro_frd_to_cam(omega_frd)
    ray = np.array([(centre0[0] - cam.cx_px) / cam.fx_px, (centre0[1] - cam.cy_px) / cam.fy_px, 1.0])
    R = Rotation.from_rotvec(w_cam * t).as_matrix()  # camera attitude relative to the start
    return cam.project_cam(R.T @ ray)[0]


@pytest.mark.parametrize("omega_frd", [(0.0, 0.0, 0.3), (0.0, 0.25, 0.0), (0.4, 0.0, 0.0), (0.2, -0.15, 0.25)])
def test_pure_rotation_moves_box_as_pinhole_model(cam, omega_frd):
    cfg = EkfConfig()
    ekf = BoxEkf(cfg, cam)
    box = np.array([400.0, 200.0, 40.0, 60.0])
    ekf.init(box)
    omega = np.array(omega_frd)
    for _ in range(100):  # 1 s at 100 Hz
        ekf.predict(0.01, omega)
    c = ekf.box[:2] + 0.5 * ekf.box[2:]
    truth = _truth_centre(cam, box[:2] + 0.5 * box[2:], omega, 1.0)
    moved = np.linalg.norm(truth - (box[:2] + 0.5 * box[2:]))
    assert moved > 50.0  # the rotation moves the target substantially
    assert np.linalg.norm(c - truth) < 1.0
    np.testing.assert_allclose(ekf.box[2:], box[2:])  # size kept constant by the process model


def test_one_long_step_is_substepped(cam):
    ekf_a, ekf_b = BoxEkf(EkfConfig(), cam), BoxEkf(EkfConfig(), cam)
    box = np.array([100.0, 100.0, 30.0, 30.0])
    ekf_a.init(box)
    ekf_b.init(box)
    omega = np.array([0.1, 0.3, 0.2])
    ekf_a.predict(0.5, omega)
    for _ in range(50):
        ekf_b.predict(0.01, omega)
    np.testing.assert_allclose(ekf_a.box, ekf_b.box, atol=0.5)


def test_no_gyro_is_constant_velocity_and_update_pulls_toward_measurement():
    ekf = BoxEkf(EkfConfig(use_gyro=True), None)
    ekf.init(np.array([10.0, 20.0, 30.0, 40.0]), np.array([100.0, -50.0]))
    ekf.predict(0.1, np.array([1.0, 1.0, 1.0]))  # no camera: rates ignored
    np.testing.assert_allclose(ekf.box, [20.0, 15.0, 30.0, 40.0])
    ekf.update(np.array([30.0, 15.0, 30.0, 40.0]))
    assert 20.0 < ekf.box[0] < 30.0
    ekf.update(np.array([np.nan, 0, 0, 0]))  # ignored
    assert np.all(np.isfinite(ekf.x))


def test_gyro_disabled_in_profile(cam):
    ekf = BoxEkf(EkfConfig(use_gyro=False), cam)
    ekf.init(np.array([400.0, 200.0, 40.0, 60.0]))
    ekf.predict(0.5, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(ekf.box, [400.0, 200.0, 40.0, 60.0])


def test_nan_gyro_does_not_poison_state(cam):
    ekf = BoxEkf(EkfConfig(), cam)
    ekf.init(np.array([400.0, 200.0, 40.0, 60.0]))
    ekf.predict(0.01, np.array([np.nan, 0.0, 0.0]))
    ekf.predict(float("nan"), None)
    ekf.predict(-1.0, None)
    assert np.all(np.isfinite(ekf.x)) and np.all(np.isfinite(ekf.kf.P))
