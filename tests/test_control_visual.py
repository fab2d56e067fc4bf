"""VisualController: equilibrium, signs in PX4 terms, limits, degraded modes, no spikes, no NaN."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import ControllerConfig, load_profile
from companion.control import VisualController
from companion.control.limits import sanitize
from companion.frames import PinholeCamera, euler_zyx_from_quat, quat_from_euler_zyx, quat_to_rot, tilt_rad, wrap_pi
from companion.messages import ImuSample, TargetEstimate, TrackState

# the paper's camera geometry (optical axis along body x, target on the horizon); the shipped
# profiles' downward mount and elevation setpoint have their own tests (test_control_robust.py)
# hover_thrust_01 pinned: unit tests of the law fly without a PX4 to read MPC_THR_HOVER from
PROFILE = load_profile("indoor").with_overrides({"camera.mount_pitch_deg": 0.0, "controller.target_elevation_deg": 0.0,
                                                 "controller.hover_thrust_01": 0.5})
CAM = PinholeCamera.from_config(PROFILE.camera)
CX, CY = CAM.cx_px, CAM.cy_px


PAPER_GAINS = {k: getattr(ControllerConfig(), k) for k in ("kp_phi", "kd_phi", "kp_tau", "kd_tau", "kp_psi", "kd_psi")}


def make(mode="paper", **over):
    """The profile's controller; in paper mode with the paper's gains (the schema's defaults)."""
    cfg = PROFILE.controller.model_copy(update={"mode": mode, **(PAPER_GAINS if mode == "paper" else {}), **over})
    return VisualController(cfg, CAM)


def imu(t=0.0, roll=0.0, pitch=0.0, yaw=0.0):
    return ImuSample(t, np.zeros(3), quat_from_euler_zyx(roll, pitch, yaw))


def est(cx, cy, t=0.0, w=60.0, h=80.0, state=TrackState.TRACKING, seq=1, since=0.0):
    box = np.array([cx - w / 2, cy - h / 2, w, h])
    return TargetEstimate(t, state, box, np.zeros(2), score=5.0, measured_box_xywh_px=box, frame_seq=seq,
                          since_update_s=since)


def run(c, e_fn, n=5, dt=0.01, **imu_kw):
    out = None
    for i in range(n):
        out = c.step(e_fn(i * dt), imu(i * dt, **imu_kw), i * dt)
    return out


def test_constructor_signature_and_protocol():
    from companion.protocols import CommandSource
    c = VisualController(PROFILE.controller, CAM)
    assert isinstance(c, CommandSource)
    assert c.mode == PROFILE.controller.mode


def test_hover_equilibrium():
    c = make("paper", pitch_accel_mps2=0.0)
    cmd = run(c, lambda t: est(CX, CY, t), n=20, yaw=0.7)
    assert cmd.source == "visual"
    assert tilt_rad(cmd.q_frd_to_ned) < 1e-9
    assert math.isclose(cmd.thrust_01, PROFILE.controller.hover_thrust_01, abs_tol=1e-9)
    assert math.isclose(euler_zyx_from_quat(cmd.q_frd_to_ned)[2], 0.7, abs_tol=1e-9)


def test_target_left_rolls_and_yaws_left():
    c = make("paper", pitch_accel_mps2=0.0)
    cmd = run(c, lambda t: est(CX - 150, CY, t), yaw=0.2)
    roll, pitch, yaw = euler_zyx_from_quat(cmd.q_frd_to_ned)
    assert roll < -0.01  # FRD: negative roll = left wing down
    assert wrap_pi(yaw - 0.2) < -1e-4  # NED: heading decreases = turn left
    assert cmd.info["e_w_px"] > 0
    c2 = make("paper", pitch_accel_mps2=0.0)
    roll_r, _, yaw_r = euler_zyx_from_quat(run(c2, lambda t: est(CX + 150, CY, t), yaw=0.2).q_frd_to_ned)
    assert roll_r > 0.01 and wrap_pi(yaw_r - 0.2) > 1e-4


def test_target_above_climbs():
    c = make("paper", pitch_accel_mps2=0.0)
    cmd = run(c, lambda t: est(CX, CY - 100, t))
    assert cmd.thrust_01 > PROFILE.controller.hover_thrust_01 + 0.05
    below = run(make("paper", pitch_accel_mps2=0.0), lambda t: est(CX, CY + 100, t))
    assert below.thrust_01 < PROFILE.controller.hover_thrust_01 - 0.05


def test_pitched_nose_down_target_on_horizon_zero_vertical_error():
    theta = math.radians(-12)
    uv = CAM.project_ned(np.array([500.0, 0.0, 0.0]), np.zeros(3), quat_to_rot(quat_from_euler_zyx(0, theta, 0)))[0]
    c = make("paper")
    cmd = run(c, lambda t: est(uv[0], uv[1], t), pitch=theta)
    assert abs(cmd.info["e_h_px"]) < 1e-6
    assert cmd.info["s_y_px"] < CY


def test_forward_push_pitches_nose_down():
    cmd = run(make("paper", pitch_accel_mps2=0.5), lambda t: est(CX, CY, t), n=30)
    assert euler_zyx_from_quat(cmd.q_frd_to_ned)[1] < -0.03
    assert math.isclose(cmd.info["a_theta_mps2"], 0.5, rel_tol=1e-6)


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(finite, finite, st.floats(0.1, 5e3), st.floats(0.1, 5e3), st.floats(-1.5, 1.5), st.floats(-1.4, 1.4),
       st.floats(-3.1, 3.1), st.sampled_from(["paper", "standoff"]), st.sampled_from(["indoor", "outdoor"]),
       st.floats(1e-4, 1.0))
def test_limits_hold_for_any_finite_input(u, v, w, h, roll, pitch, yaw, mode, prof, dt):
    p = load_profile(prof)
    cfg = p.controller.model_copy(update={"mode": mode, "hover_thrust_01": 0.5})
    c = VisualController(cfg, PinholeCamera.from_config(p.camera))
    for i in range(3):
        box = np.array([u + 3 * i, v - 2 * i, w, h])
        e = TargetEstimate(i * dt, TrackState.TRACKING, box, np.zeros(2), measured_box_xywh_px=box, frame_seq=i)
        cmd = c.step(e, imu(i * dt, roll, pitch, yaw), i * dt)
        assert np.all(np.isfinite(cmd.q_frd_to_ned)) and math.isfinite(cmd.thrust_01)
        assert cfg.thrust_min_01 <= cmd.thrust_01 <= cfg.thrust_max_01
        assert tilt_rad(cmd.q_frd_to_ned) <= math.radians(cfg.tilt_max_deg) + 1e-6
        yaw_off = cmd.info.get("yaw_offset_rad", 0.0)
        assert abs(yaw_off) <= math.radians(cfg.yaw_rate_max_degps) / cfg.px4_yaw_p + 1e-9
        assert sanitize(cmd, cfg.thrust_min_01, cfg.thrust_max_01, cfg.tilt_max_deg) is not None


@pytest.mark.parametrize("bad", ["box", "q", "t", "gyro"])
def test_nan_inputs_give_a_safe_fallback(bad):
    c = make("standoff")
    run(c, lambda t: est(CX - 100, CY, t))
    e = est(CX, CY, 0.1)
    if bad == "box":
        e = TargetEstimate(0.1, TrackState.TRACKING, np.array([np.nan, 1, 2, 3]), np.zeros(2))
    i = ImuSample(0.1, np.zeros(3), np.array([np.nan, 0, 0, 0]) if bad == "q" else quat_from_euler_zyx(0, 0, 0.4))
    t = math.nan if bad == "t" else 0.1
    if bad == "gyro":
        i = ImuSample(0.1, np.array([np.nan, 0, 0]), quat_from_euler_zyx(0, 0, 0.4))
    cmd = c.step(e, i, t)
    assert np.all(np.isfinite(cmd.q_frd_to_ned)) and math.isfinite(cmd.thrust_01) and math.isfinite(cmd.t_s)
    assert cmd.source == "fallback" and cmd.info["reason"]
    assert tilt_rad(cmd.q_frd_to_ned) < 1e-9 and cmd.thrust_01 == PROFILE.controller.hover_thrust_01
    # and it recovers on the next good sample, with no derivative spike
    nxt = c.step(est(CX - 100, CY, 0.11), imu(0.11), 0.11)
    assert nxt.source == "visual" and nxt.info["de_w_pxps"] == 0.0


def test_lost_and_none_level_at_hover_on_current_heading():
    c = make("paper")
    run(c, lambda t: est(CX - 200, CY, t))
    for e in (None, est(CX - 200, CY, 0.1, state=TrackState.LOST), est(CX, CY, 0.1, state=TrackState.IDLE)):
        cmd = c.step(e, imu(0.1, roll=0.1, pitch=-0.2, yaw=1.1), 0.1)
        assert cmd.source == "level-out"
        assert tilt_rad(cmd.q_frd_to_ned) < 1e-9
        assert cmd.thrust_01 == PROFILE.controller.hover_thrust_01
        assert math.isclose(euler_zyx_from_quat(cmd.q_frd_to_ned)[2], 1.1, abs_tol=1e-9)
    assert c.a_theta == 0.0


def test_no_derivative_spike_on_first_frame_and_reacquisition():
    c = make("paper", pitch_accel_mps2=0.0)
    first = c.step(est(CX - 300, CY - 100, 0.0), imu(0.0), 0.0)
    assert first.info["de_w_pxps"] == 0.0 and first.info["de_h_pxps"] == 0.0
    # coasting, then re-acquired 250 px away: the step must not see a 25000 px/s derivative
    for i in range(1, 20):
        c.step(est(CX - 300, CY - 100, i * 0.01, state=TrackState.COASTING, since=i * 0.01), imu(i * 0.01), i * 0.01)
    back = c.step(est(CX - 50, CY, 0.2), imu(0.2), 0.2)
    assert back.info["de_w_pxps"] == 0.0 and back.info["derivative_restart"]
    # a long gap also restarts
    gap = c.step(est(CX + 100, CY, 1.0), imu(1.0), 1.0)
    assert gap.info["de_w_pxps"] == 0.0
    # but a normal step does differentiate
    nxt = c.step(est(CX + 90, CY, 1.01), imu(1.01), 1.01)
    assert nxt.info["de_w_pxps"] > 0.0


def test_coasting_decays_push_and_bounds_lateral():
    c = make("paper", pitch_accel_mps2=0.5)
    tracked = run(c, lambda t: est(CX - 40, CY, t), n=30)
    a_y0 = tracked.info["a_y_mps2"]
    assert a_y0 > 0
    pushes = []
    for i in range(1, 150):
        t = 0.3 + i * 0.01
        cmd = c.step(est(CX - 400, CY + 200, t, state=TrackState.COASTING, since=i * 0.01), imu(t), t)
        pushes.append(cmd.info["a_theta_mps2"])
        assert abs(cmd.info["a_y_mps2"]) <= abs(a_y0) + 1e-12
        assert abs(cmd.info["a_z_mps2"]) <= abs(tracked.info["a_z_mps2"]) + 1e-12
    assert pushes[-1] < 0.06 * 0.5 and all(b <= a + 1e-12 for a, b in zip(pushes, pushes[1:]))


def test_standoff_pushes_when_small_and_backs_off_when_large():
    # (a push bound of 2 m/s^2: room to see the regulator work; indoor flies 0.5)
    # 1 s: past the push's ramp-in (accel_filter_s)
    far = run(make("standoff", pitch_accel_mps2=2.0), lambda t: est(CX, CY, t, h=40, seq=int(t * 100)), n=100)
    near = run(make("standoff", pitch_accel_mps2=2.0), lambda t: est(CX, CY, t, h=400, seq=int(t * 100)), n=100)
    at = run(make("standoff", pitch_accel_mps2=2.0), lambda t: est(CX, CY, t, h=0.35 * 544, seq=int(t * 100)), n=100)
    assert far.info["a_bar_mps2"] > 0.5 and near.info["a_bar_mps2"] < -0.1 and abs(at.info["a_bar_mps2"]) < 1e-6


def test_standoff_push_ramps_in_from_zero():
    """No pitch jolt when OFFBOARD engages: the first command has no forward push, then it ramps."""
    c = make("standoff", pitch_accel_mps2=2.0)
    first = c.step(est(CX, CY, 0.0, h=40, seq=0), imu(0.0), 0.0)
    assert abs(first.info["a_bar_mps2"]) < 1e-9
    pushes = [c.step(est(CX, CY, 0.01 * i, h=40, seq=i), imu(0.01 * i), 0.01 * i).info["a_bar_mps2"] for i in range(1, 100)]
    assert all(b >= a - 1e-9 for a, b in zip(pushes, pushes[1:])) and pushes[-1] > 0.5


def test_standoff_brakes_on_fast_growth():
    """Same size, but growing fast (short time to contact) -> braking."""
    c = make("standoff", pitch_accel_mps2=2.0)
    h0 = 0.2 * 544
    cmd = None
    for i in range(60):  # h grows 60 %/s: time to contact ~1.7 s < 2.5 s
        t = i * 0.01
        cmd = c.step(est(CX, CY, t, h=h0 * math.exp(0.6 * t), seq=i // 3), imu(t), t)
    steady = run(make("standoff", pitch_accel_mps2=2.0), lambda t: est(CX, CY, t, h=h0 * math.exp(0.6 * 0.59), seq=0), n=3)
    assert cmd.info["eta_1ps"] > 0.4
    assert cmd.info["a_bar_mps2"] < steady.info["a_bar_mps2"] - 1.0


def test_standoff_push_is_bounded_by_the_view():
    """A fixed camera pitches with the push: a_bar never asks for a pitch that puts the box out."""
    p = load_profile("outdoor")
    c = VisualController(p.controller.model_copy(update={"hover_thrust_01": 0.5}), PinholeCamera.from_config(p.camera))
    cmd = run(c, lambda t: est(CX, CY, t, h=15, seq=int(t * 100)), n=10)  # tiny, far box: full push
    half_fov = 0.5 * CAM.vertical_fov_rad()
    assert cmd.info["a_bar_mps2"] <= cmd.info["a_view_max_mps2"] + 1e-12
    assert math.atan2(cmd.info["a_view_max_mps2"], 9.80665) < half_fov
    assert cmd.info["a_view_max_mps2"] < p.controller.pitch_accel_mps2


def test_paper_and_standoff_modes_switch_at_run_time():
    c = make("standoff")
    assert c.gains.kp_tau == PROFILE.controller.kp_tau  # one set of gains, whichever mode flies
    c.mode = "paper"
    assert c.gains.kp_tau == PROFILE.controller.kp_tau
    cmd = run(c, lambda t: est(CX, CY, t))
    assert cmd.info["mode"] == "paper" and math.isclose(cmd.info["a_bar_mps2"], PROFILE.controller.pitch_accel_mps2)


def test_the_forward_push_field_bounds_the_standoff_push():
    """controller.pitch_accel_mps2 is the paper mode's push and the stand-off push's bound: a tiny
    far box asks for the full push, which is exactly that field (below the view bound)."""
    for a_max in (0.3, 0.5):  # (below the box-free speed bound over these 2 s)
        c = make("standoff", pitch_accel_mps2=a_max)
        cmd = run(c, lambda t: est(CX, CY, t, h=40, seq=int(t * 100)), n=200)
        assert math.isclose(cmd.info["a_bar_mps2"], a_max, rel_tol=0.01)  # (its low-pass has converged)


def test_pitching_at_a_far_target_gives_no_vertical_error_rate():
    """Pitch up at 0.5 rad/s toward a far target on the horizon: the box slides down the image, the
    setpoint (pitch-compensated, its rate from the gyro) slides with it: e_h and de_h stay ~0."""
    c = make("paper", pitch_accel_mps2=0.0)
    cmd = None
    for i in range(30):
        t = i * 0.01
        theta = -0.2 + 0.5 * t
        R = quat_to_rot(quat_from_euler_zyx(0.0, theta, 0.0))
        uv = CAM.project_ned(np.array([1000.0, 0.0, 0.0]), np.zeros(3), R)[0]
        cmd = c.step(est(uv[0], uv[1], t), ImuSample(t, np.array([0.0, 0.5, 0.0]), quat_from_euler_zyx(0, theta, 0)), t)
    assert abs(cmd.info["e_h_px"]) < 1e-6
    assert abs(cmd.info["de_h_pxps"]) < 5.0  # vs f_y * 0.5 = 260 px/s of image motion


def test_a_reused_estimate_is_carried_by_the_rotation():
    """The app reuses the last estimate when the tracker is busy: pitching at q, the stale box is
    moved by the rotation flow to now, so e_h equals the fresh box's (far target on the horizon)."""
    q_rate, theta0, t_est, t_now = 0.4, -0.1, 1.0, 1.05
    R0 = quat_to_rot(quat_from_euler_zyx(0.0, theta0, 0.0))
    uv0 = CAM.project_ned(np.array([1000.0, 0.0, 0.0]), np.zeros(3), R0)[0]
    theta1 = theta0 + q_rate * (t_now - t_est)
    c = make("paper", pitch_accel_mps2=0.0)
    stale = c.step(est(uv0[0], uv0[1], t_est), ImuSample(t_now, np.array([0.0, q_rate, 0.0]),
                                                         quat_from_euler_zyx(0, theta1, 0)), t_now)
    assert math.isclose(stale.info["estimate_age_s"], 0.05)
    assert abs(stale.info["e_h_px"]) < 0.5  # uncompensated: f * 0.02 rad = 10 px
