"""The gyro sign chain, link by link, and the tracker's handling of frame latency.

Nose-down pitch = negative pitch rate q (body FRD); camera x = body y (mount pitch 0), so the
rotation flow of a static point is UP (dv < 0).  Each link is tested directly (no full flight):
the rotorpy vehicle's omega against its attitude, the camera model against the EKF prediction,
the mock PX4 (a separate process, real UDP, MAVSDK) against ``AutopilotLink.imu()``, and the
tracker fed a frame captured before its state time (the OFFBOARD-start jolt regression).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from companion.config import load_profile  # noqa: E402
from companion.frames import PinholeCamera, quat_from_euler_zyx, quat_to_rot  # noqa: E402
from companion.messages import BoxPrompt, Detections, TrackState  # noqa: E402
from companion.tracking.tracker import Tracker  # noqa: E402
from tools import diag_gyro_chain as diag  # noqa: E402


@pytest.fixture(scope="module")
def profile():
    return load_profile("indoor")


def test_rotorpy_vehicle_omega_is_the_frd_rate_of_its_attitude():
    pairs = diag.vehicle_rates_vs_attitude(pitch_deg=-6.5)[5:]
    w = np.array([p[0] for p in pairs])
    fd = np.array([p[1] for p in pairs])
    assert np.max(np.abs(w - fd)) < 0.05
    assert np.all(w[:, 1] < 0) and np.all(fd[:, 1] < 0)  # nose-down: q < 0 in FRD


def test_camera_and_ekf_agree_a_nose_down_pitch_moves_the_image_up(profile):
    cam = PinholeCamera.from_config(profile.camera)
    true_dv, ekf_dv = diag.camera_vs_ekf(cam, profile.tracker.ekf, pitch_deg=-6.5)
    assert true_dv < -50  # ~ f tan(6.5 deg) = 59 px up
    assert ekf_dv == pytest.approx(true_dv, rel=0.03)


@pytest.mark.timeout(90)
@pytest.mark.parametrize("rate", [[0.0, -0.3, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, -0.25]])
def test_mock_rate_reaches_the_app_with_its_sign(rate):
    gyro, att = diag.read_link_rates(rate, seconds=1.0)
    assert len(gyro) >= 10
    assert np.allclose(np.median(gyro, axis=0), rate, atol=0.02)
    if rate[1]:
        t = np.array([a[0] for a in att])
        p = np.unwrap([a[1] for a in att])
        assert np.polyfit(t - t[0], p, 1)[0] == pytest.approx(rate[1], abs=0.05)  # the attitude agrees


def _dets(t, box, cam):
    return Detections(t_s=t, frame_seq=int(t * 100), image_size_wh_px=(cam.width_px, cam.height_px),
                      boxes_xywh_px=np.array([box], np.float32), scores=np.ones(1, np.float32))


def _true_box(cam, pitch_rad, size=40.0):
    """The image box of a static far point ahead at a given pitch (FRD->NED, nose-down < 0)."""
    uv = cam.project_ned(np.array([[8.0, 0.0, -1.5]]), np.array([0.0, 0.0, -1.5]),
                         quat_to_rot(quat_from_euler_zyx(0.0, pitch_rad, 0.0)))[0]
    return np.array([uv[0] - size / 2, uv[1] - size / 2, size, size])


@pytest.mark.parametrize("latency_s", [0.0, 0.05, 0.1, 0.2])
def test_late_frames_during_a_nose_down_pitch_do_not_teach_the_ekf_a_downward_velocity(profile, latency_s):
    """Pitch nose-down at q = -0.6 rad/s for 0.3 s, then hold; frames (30 Hz) reach the tracker
    ``latency_s`` after capture while predict runs at 100 Hz with the true rate.  The prediction at
    each association must stay on the frame's true box and, once the rotation stops, the box must
    not be predicted to move DOWN (the OFFBOARD-start symptom: a stale box fused into the state
    'now' made the velocity learn minus the gyro flow)."""
    cam = PinholeCamera.from_config(profile.camera)
    q_rate, t_rot = -0.6, 0.3

    def pitch(t):
        return q_rate * min(max(t, 0.0), t_rot)

    def gyro(t):
        return np.array([0.0, q_rate if 0.0 <= t < t_rot else 0.0, 0.0])

    trk = Tracker(profile.tracker, cam)
    t0 = -0.5
    trk.start(None, _dets(t0, _true_box(cam, pitch(t0)), cam), BoxPrompt(_true_box(cam, pitch(t0))))
    frames = [t0 + k / 30.0 for k in range(1, 40)]
    tau, v_max = t0, 0.0
    while tau < 0.9:
        tau = round(tau + 0.01, 6)
        trk.predict(tau, gyro(tau))
        while frames and frames[0] + latency_s <= tau + 1e-9:
            tf = frames.pop(0)
            box = _true_box(cam, pitch(tf))
            est = trk.update(None, _dets(tf, box, cam))
            assert est.state == TrackState.TRACKING
            v_max = max(v_max, abs(float(trk.ekf.velocity[1])))
    v_after = trk.ekf.velocity[1]
    y_now = trk.ekf.box[1]
    trk.predict(tau + 0.2, np.zeros(3))
    drift_down = trk.ekf.box[1] - y_now
    # before the fix: max |v| 41 / 71 / 129 px/s at 50 / 100 / 200 ms (the gyro explains all motion)
    assert v_max < 20.0, f"EKF velocity reached {v_max:.0f} px/s: it learned the (stale) gyro flow"
    assert abs(v_after) < 20.0, f"EKF velocity {v_after:+.0f} px/s after the rotation stopped"
    assert drift_down < 4.0, f"prediction drifts {drift_down:+.1f} px DOWN in 0.2 s with no rotation"
    # the whole pitch moved the image UP by f tan(0.18 rad) ~ 95 px, and the tracker followed
    assert trk.ekf.box[1] < _true_box(cam, 0.0)[1] - 80.0


def test_prediction_at_association_is_the_frames_time(profile):
    """A frame captured 0.15 s before the state time is compared with the prediction AT its time."""
    cam = PinholeCamera.from_config(profile.camera)
    trk = Tracker(profile.tracker, cam)
    b0 = _true_box(cam, 0.0)
    trk.start(None, _dets(0.0, b0, cam), BoxPrompt(b0))
    for k in range(1, 31):  # pitch nose-down 0.3 s at -0.5 rad/s
        trk.predict(k * 0.01, np.array([0.0, -0.5, 0.0]))
    moved = trk._motion_since(0.15)
    assert moved[1] < -0.1 * cam.fy_px * 0.5  # the prediction moved up over (0.15, 0.3]
    assert moved[1] == pytest.approx(0.5 * (trk.ekf.box[1] - b0[1]), rel=0.1)
    assert math.isclose(float(trk._motion_since(0.3)[1]), 0.0, abs_tol=1e-9)
