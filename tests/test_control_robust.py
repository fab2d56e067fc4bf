"""Flying height (camera mount + elevation setpoint) and robustness to a loose, jumpy, low-rate
detector: speed bound without the box, size gate, derivative across box jumps, correction slew."""

import math

import numpy as np

from companion.config import load_profile
from companion.control import VisualController, law
from companion.control.standoff import StandoffRegulator
from companion.frames import PinholeCamera, quat_from_euler_zyx, quat_to_rot
from companion.messages import ImuSample, TargetEstimate, TrackState

IND = load_profile("indoor").with_overrides({"controller.hover_thrust_01": 0.5})  # no PX4 to read it from


def cam(mount_deg):
    c = IND.camera
    return PinholeCamera(c.fx_px, c.fy_px, c.cx_px, c.cy_px, c.width_px, c.height_px, mount_deg)


def est(cx, cy, t, w=60.0, h=80.0, seq=1):
    box = np.array([cx - w / 2, cy - h / 2, w, h])
    return TargetEstimate(t, TrackState.TRACKING, box, np.zeros(2), score=5.0, measured_box_xywh_px=box,
                          frame_seq=seq)


def imu(t, pitch=0.0):
    return ImuSample(t, np.zeros(3), quat_from_euler_zyx(0.0, pitch, 0.0))


def test_setpoint_is_the_image_of_the_wanted_line_of_sight():
    """s_y = c_y + f_y tan(theta + mu - eps) is where a far point at elevation eps projects, for
    any body pitch theta and mount mu (negative mu = camera looking down)."""
    for mu in (-20.0, -8.0, 0.0, 10.0):
        c = cam(mu)
        for theta in (-0.3, 0.0, 0.2):
            for eps in (-0.25, 0.0, 0.1):
                p = 1000.0 * np.array([math.cos(eps), 0.0, -math.sin(eps)])  # NED: - = up
                uv = c.project_ned(p, np.zeros(3), quat_to_rot(quat_from_euler_zyx(0.0, theta, 0.0)))[0]
                s = law.pitch_compensated_setpoint(c, theta, eps)
                assert abs(s[1] - uv[1]) < 1e-6 and abs(s[0] - uv[0]) < 1e-6


def test_camera_looking_down_flies_above_the_target():
    """Mount -15 deg, elevation -15 deg, target at the stand-off size: a target 15 deg below the
    horizon is centred (no vertical error); one on the horizon (the drone at its centre height, the
    paper's equilibrium) asks to climb."""
    cfg = IND.controller.model_copy(update={"target_elevation_deg": -15.0})
    c = cam(-15.0)
    h_star = cfg.standoff.target_height_frac * c.height_px
    # a target 15 deg below the horizon appears at the image centre for a level drone
    ctrl = VisualController(cfg, c)
    cmd = None
    for i in range(5):
        cmd = ctrl.step(est(c.cx_px, c.cy_px, i * 0.01, h=h_star, seq=1), imu(i * 0.01), i * 0.01)
    assert abs(cmd.info["e_h_px"]) < 1e-6
    # on the horizon: above the centre by f tan 15 deg -> e_h > 0 -> climb
    ctrl = VisualController(cfg, c)
    v = c.cy_px - c.fy_px * math.tan(math.radians(15.0))
    for i in range(5):
        cmd = ctrl.step(est(c.cx_px, v, i * 0.01, h=h_star, seq=1), imu(i * 0.01), i * 0.01)
    assert cmd.info["e_h_px"] > 100.0 and cmd.info["a_z_mps2"] > 0.0
    assert cmd.thrust_01 > cfg.hover_thrust_01


def test_elevation_keeps_a_constant_height_above_the_target():
    """tan eps = tan eps* min(h / h*, 1): d tan eps is the same at every range d >= d* (h = f H / d)."""
    cfg = IND.controller.model_copy(update={"target_elevation_deg": -15.0, "mode": "paper"})
    c = cam(-15.0)
    ctrl = VisualController(cfg, c)
    H = 1.1
    h_star = cfg.standoff.target_height_frac * c.height_px
    d_star = c.fy_px * H / h_star
    want = d_star * math.tan(math.radians(15.0))
    for d in (1.01 * d_star, 6.0, 12.0):
        h = c.fy_px * H / d
        eps = ctrl._elevation(np.array([0.0, 0.0, 50.0, h]))
        assert math.isclose(-d * math.tan(eps), want, rel_tol=1e-9)
    # inside the stand-off the elevation stays eps* (no climb on a box grown by the top face)
    assert math.isclose(ctrl._elevation(np.array([0.0, 0.0, 50.0, 2.0 * h_star])), math.radians(-15.0))


def test_sim_gives_the_app_the_simulated_camera():
    from companion.sim.drivers.common import camera_from_profile, sim_profile
    base = IND.with_overrides({"camera.mount_pitch_deg": 0.0, "sim.camera_mount_pitch_deg": -12.0})
    prof = sim_profile(base, perception="oracle", width=None, height=None)
    assert prof.camera.mount_pitch_deg == -12.0
    app_cam = PinholeCamera.from_config(prof.camera)
    assert np.allclose(app_cam.R_cam_to_frd, camera_from_profile(prof).R_cam_to_frd)
    for name in ("indoor", "outdoor"):  # the shipped profiles agree already
        p = load_profile(name)
        assert p.camera.mount_pitch_deg == p.sim.camera_mount_pitch_deg == p.controller.target_elevation_deg


def test_speed_bound_does_not_trust_the_box():
    """A box that never grows (a too-small, jumpy detection reads as 'far, not closing') would ask
    for full push forever; the integral of the commanded acceleration caps the speed at v_max."""
    so = IND.controller.standoff.model_copy(update={"accel_filter_s": 0.0, "speed_model_leak_per_s": 0.2})
    r = StandoffRegulator(so, 544, 520.0, IND.controller.pitch_accel_mps2)
    v_true, a = 0.0, 0.0
    for i in range(3000):  # 30 s at 100 Hz; true drag 0.35/s, faster than the model's leak
        t = i * 0.01
        a, _ = r.step(t, 20.0, i // 10)
        r.observe_accel(t, a)
        v_true += 0.01 * (a - 0.35 * v_true)
    assert r.v_model <= so.speed_max_mps * 1.02
    assert v_true <= so.speed_max_mps
    assert a <= so.speed_model_leak_per_s * so.speed_max_mps + 0.1


def test_size_gate_ignores_a_box_jump_and_accepts_a_real_change():
    so = IND.controller.standoff.model_copy(update={"accel_filter_s": 0.0})
    r = StandoffRegulator(so, 544, 520.0, IND.controller.pitch_accel_mps2)
    seq = 0
    for i in range(200):  # steady 100 px box at 10 Hz
        if i % 10 == 0:
            seq += 1
        _, info = r.step(i * 0.01, 100.0, seq)
    eta0 = info["eta_1ps"]
    _, info = r.step(2.0, 50.0, seq + 1)  # one half-size box: a jump
    assert info["size_gated"] and abs(info["eta_1ps"] - eta0) < 0.05
    for k in range(2, 4 + so.size_gate_max_rejects):  # it stays: a real change, taken within a few frames
        _, info = r.step(2.0 + 0.1 * (k - 1), 50.0, seq + k)
    assert math.isclose(math.exp(r.filter.x[0]), 50.0, rel_tol=0.1)


def test_derivative_spreads_a_measurement_jump_over_the_frame_interval():
    """A 5 Hz box that jumps 40 px at a new frame: the rate it enters with is 40 px / 0.2 s, not
    40 px / 10 ms (which, through k_d, was the thrust bang-bang at low frame rates)."""
    cfg = IND.controller.model_copy(update={"mode": "paper", "target_elevation_deg": 0.0, "derivative_filter_s": 0.0})
    c = cam(0.0)
    ctrl = VisualController(cfg, c)
    for i in range(20):
        cmd = ctrl.step(est(c.cx_px, c.cy_px, i * 0.01, seq=1), imu(i * 0.01), i * 0.01)
    cmd = ctrl.step(est(c.cx_px, c.cy_px + 40.0, 0.2, seq=2), imu(0.2), 0.2)
    assert abs(cmd.info["de_h_pxps"]) <= 40.0 / 0.2 + 1e-6


def test_corrections_are_slew_limited():
    cfg = IND.controller.model_copy(update={"mode": "paper", "target_elevation_deg": 0.0, "pitch_accel_mps2": 0.0})
    c = cam(0.0)
    ctrl = VisualController(cfg, c)
    a_prev = None
    for i in range(30):
        v = c.cy_px if i < 10 else c.cy_px - 200.0  # the box jumps 200 px up
        cmd = ctrl.step(est(c.cx_px, v, i * 0.01, seq=i // 10), imu(i * 0.01), i * 0.01)
        if a_prev is not None:
            assert abs(cmd.info["a_z_mps2"] - a_prev) <= cfg.correction_jerk_max_mps3 * 0.01 + 1e-9
        a_prev = cmd.info["a_z_mps2"]
    assert a_prev > 0.0


def test_vertical_correction_has_its_own_bound():
    cfg = IND.controller.model_copy(update={"mode": "paper", "target_elevation_deg": 0.0, "pitch_accel_mps2": 0.0})
    cfg = cfg.model_copy(update={"vertical_accel_max_mps2": 1.0})
    c = cam(0.0)
    ctrl = VisualController(cfg, c)
    cmd = None
    for i in range(200):  # target far above the setpoint for 2 s: the climb saturates at the bound
        cmd = ctrl.step(est(c.cx_px, 10.0, i * 0.01, seq=i // 10), imu(i * 0.01), i * 0.01)
    assert math.isclose(cmd.info["a_z_mps2"], cfg.vertical_accel_max_mps2)
    assert cmd.thrust_01 <= cfg.hover_thrust_01 * (1 + cfg.vertical_accel_max_mps2 / 9.80665) + 1e-9


def test_a_shrunk_box_is_believed_later_than_a_grown_one():
    so = IND.controller.standoff.model_copy(update={"accel_filter_s": 0.0, "size_gate_max_rejects": 2,
                                                    "size_gate_max_rejects_shrink": 6})
    for h_new, n_expected in ((50.0, 6), (200.0, 2)):
        r = StandoffRegulator(so, 544, 520.0, IND.controller.pitch_accel_mps2)
        seq = 0
        for i in range(200):
            if i % 10 == 0:
                seq += 1
            r.step(i * 0.01, 100.0, seq)
        n = 0
        for k in range(1, 20):  # consecutive jumped frames, each 1 ms apart: the filter cannot drift
            _, info = r.step(2.0 + 0.001 * k, h_new, seq + k)
            n = k
            if not info["size_gated"]:
                break
        assert n == n_expected


def test_a_box_of_implausible_aspect_only_brakes():
    """The detector's part-of-the-target boxes change the aspect abruptly (26 x 116 px where the
    bin was 98 x 189): not fed to the size filter, and the push may not be positive."""
    so = IND.controller.standoff.model_copy(update={"accel_filter_s": 0.0, "aspect_tol": 1.3,
                                                    "speed_model_leak_per_s": 0.0})
    r = StandoffRegulator(so, 544, 520.0, IND.controller.pitch_accel_mps2)
    seq = 0
    for i in range(200):  # a far, plausible box: the regulator pushes
        if i % 10 == 0:
            seq += 1
        a, info = r.step(i * 0.01, 60.0, seq, 30.0)
    assert a > 0.0 and not info["aspect_implausible"]
    h_before = math.exp(r.filter.x[0])
    a, info = r.step(2.0, 25.0, seq + 1, 25.0)  # a square part: aspect 1 vs 2
    assert info["aspect_implausible"] and info["size_gated"] and a <= 0.0
    r.v_model = 1.0  # moving forward at the speed we commanded: brake it
    a, info = r.step(2.05, 25.0, seq + 11, 25.0)
    assert math.isclose(a, -1.0)
    assert math.isclose(math.exp(r.filter.x[0]), h_before, rel_tol=0.02)
    a, info = r.step(2.1, 61.0, seq + 2, 30.0)  # the whole target again
    assert not info["aspect_implausible"] and a > 0.0


def test_a_box_of_implausible_aspect_is_not_chased():
    cfg = IND.controller.model_copy(update={"mode": "standoff", "target_elevation_deg": 0.0})
    cfg = cfg.model_copy(update={"standoff": cfg.standoff.model_copy(update={"aspect_tol": 1.3})})
    c = cam(0.0)
    ctrl = VisualController(cfg, c)
    for i in range(100):  # a plausible 40 x 80 box, centred
        cmd = ctrl.step(est(c.cx_px, c.cy_px, i * 0.01, w=40, h=80, seq=i // 10), imu(i * 0.01), i * 0.01)
    for i in range(100, 200):  # a flat 90 x 25 part, far below and to the left: not followed
        cmd = ctrl.step(est(c.cx_px - 200, c.cy_px + 200, i * 0.01, w=90, h=25, seq=i // 10), imu(i * 0.01), i * 0.01)
        assert cmd.info["aspect_implausible"]
    assert abs(cmd.info["a_z_mps2"]) < 1e-9 and abs(cmd.info["a_y_mps2"]) < 1e-9
    assert cmd.info["yaw_offset_rad"] == 0.0 and cmd.info["a_bar_mps2"] <= 0.0
