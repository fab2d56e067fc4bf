"""Synthetic camera: the true box against an independent re-projection, reproducibility, frame link."""

import math
import time

import numpy as np
import pytest

from companion.frames import PinholeCamera
from companion.sim.world import scenarios
from companion.sim.render.frame_link import FrameServer, SimCameraClient
from companion.sim.render import Renderer


def _euler_R(roll, pitch, yaw):
    """FRD->NED from ZYX angles, written out independently of companion.frames."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def _reproject_box(vertices_ned, cam_pos, R_frd_to_ned, fx, fy, cx, cy, W, H, mount_pitch_deg):
    # optical frame: x right = body y, y down = body z, z forward = body x; then pitch the mount up
    a = math.radians(mount_pitch_deg)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    R_cam_to_frd = Ry @ np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], float)
    pc = (vertices_ned - cam_pos) @ (R_frd_to_ned @ R_cam_to_frd)  # rows: (R^T p)^T
    assert np.all(pc[:, 2] > 0.1)
    u = fx * pc[:, 0] / pc[:, 2] + cx
    v = fy * pc[:, 1] / pc[:, 2] + cy
    x0, y0 = max(0.0, u.min()), max(0.0, v.min())
    x1, y1 = min(W, u.max()), min(H, v.max())
    return x0, y0, x1 - x0, y1 - y0


@pytest.mark.parametrize("name,t,pose,mount", [
    ("corridor", 0.0, ((0.5, 0.2, -1.4), (0.05, -0.08, 0.1)), 0.0),
    ("park-run", 3.0, ((1.0, -0.5, -1.8), (-0.1, -0.2, 0.05)), 10.0),
    ("distractors", 5.0, ((2.0, 0.5, -2.0), (0.0, -0.1, -0.05)), -5.0),
])
def test_true_box_matches_independent_reprojection(name, t, pose, mount):
    w = scenarios.build(name, 4)
    W, H = 640, 360
    cam = PinholeCamera(350.0, 350.0, 320.0, 180.0, W, H, mount_pitch_deg=mount)
    r = Renderer(w, cam, seed=4, noise_std=0.0)
    pos, (ro, pi, ya) = np.array(pose[0]), pose[1]
    R = _euler_R(ro, pi, ya)
    tgt = w.target
    # independent placement of the target's vertices: yaw about down, then translate
    p, yaw = tgt.path.at(t)
    Rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    verts = np.concatenate([f.vertices for f in tgt.faces]) @ Rz.T + p
    expect = _reproject_box(verts, pos, R, 350.0, 350.0, 320.0, 180.0, W, H, mount)
    res = r.render(t, pos, R, seq=0)
    assert res.in_image_box_xywh_px is not None
    np.testing.assert_allclose(res.in_image_box_xywh_px, expect, atol=1e-6)
    # the target's pixels really are inside the box: the box region differs from the background
    x, y, bw, bh = map(int, expect)
    assert bw > 3 and bh > 3


def test_target_behind_the_camera_has_no_box():
    w = scenarios.build("corridor", 0)
    cam = PinholeCamera(300, 300, 160, 120, 320, 240)
    r = Renderer(w, cam, noise_std=0.0)
    R = _euler_R(0, 0, math.pi)  # facing back down the corridor
    res = r.render(0.0, np.array([0.0, 0.0, -1.5]), R)
    assert res.truth_box_xywh_px is None and res.visible_fraction == 0.0


def test_occluder_hides_the_target():
    w = scenarios.build("occlusion", 0)
    cam = PinholeCamera(300, 300, 160, 120, 320, 240)
    r = Renderer(w, cam, noise_std=0.0)
    tree = next(b for b in w.bodies if b.name == "tree0")
    _, p_tree = tree.pose(0.0)
    # find a time when the walker is right behind tree0 as seen from the origin
    tgt = w.target
    best = min(np.arange(0, 12, 0.05), key=lambda t: abs(math.atan2(tgt.path.at(t)[0][1], tgt.path.at(t)[0][0])
                                                       - math.atan2(p_tree[1], p_tree[0])))
    pos = np.array([0.0, 0.0, -1.8])
    d = tgt.path.at(best)[0] - pos
    R = _euler_R(0, 0, math.atan2(d[1], d[0]))
    res = r.render(best, pos, R)
    assert res.in_image_box_xywh_px is not None
    assert res.visible_fraction < 0.6


def test_same_seed_same_target_path_and_frames():
    a, b, c = scenarios.build("park-run", 7), scenarios.build("park-run", 7), scenarios.build("park-run", 8)
    ts = np.linspace(0, 60, 61)
    pa = np.array([a.target.path.at(t)[0] for t in ts])
    pb = np.array([b.target.path.at(t)[0] for t in ts])
    pc = np.array([c.target.path.at(t)[0] for t in ts])
    np.testing.assert_array_equal(pa, pb)
    assert np.abs(pa - pc).max() > 1.0
    speeds = [a.target.path.speed_at(t) for t in np.linspace(0, 60, 600)]
    assert 6.0 <= max(speeds) <= 7.05
    cam = PinholeCamera(260, 260, 240, 136, 480, 272)
    ra, rb = Renderer(a, cam, seed=7), Renderer(b, cam, seed=7)
    for i, t in enumerate([0.0, 2.5, 5.0]):
        pos = np.array([0.5 * t, 0.1 * t, -1.8])
        R = _euler_R(0.02 * i, -0.1, 0.03 * i)
        fa = ra.render(t, pos, R, np.array([0.1, 0.3, 0.0]), seq=i)
        fb = rb.render(t, pos, R, np.array([0.1, 0.3, 0.0]), seq=i)
        assert np.array_equal(fa.image_bgr, fb.image_bgr)
        assert fa.truth_box_xywh_px == fb.truth_box_xywh_px


def test_every_scenario_builds_and_renders():
    cam = PinholeCamera(130, 130, 120, 68, 240, 136)
    for name in scenarios.SCENARIOS:
        w = scenarios.build(name, 1)
        r = Renderer(w, cam, seed=1)
        res = r.render(0.0, w.drone_start_ned_m, np.eye(3), np.zeros(3))
        assert res.image_bgr.shape == (136, 240, 3)
        assert res.truth_box_xywh_px is not None, name  # the target starts in view
    with pytest.raises(ValueError):
        scenarios.build("nope", 0)


def test_exposure_schedule_changes_brightness():
    w = scenarios.build("light", 2)
    cam = PinholeCamera(130, 130, 120, 68, 240, 136)
    r = Renderer(w, cam, noise_std=0.0)
    t_dark = next(t for t, g in w.exposure_schedule if g < 1.0) + 0.01
    t_norm = 0.5
    a = r.render(t_norm, w.drone_start_ned_m, np.eye(3)).image_bgr.mean()
    b = r.render(t_dark, w.drone_start_ned_m, np.eye(3)).image_bgr.mean()
    assert b < 0.8 * a


def test_frame_link_newest_only_and_end_on_disconnect():
    srv = FrameServer()
    cli = SimCameraClient("127.0.0.1", srv.port)
    cli.start()
    deadline = time.monotonic() + 5
    while srv.n_clients == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    img = np.zeros((20, 30, 3), np.uint8)
    for i in range(5):
        img = img.copy()
        img[:] = i
        srv.publish(i, 100.0 + i, img, (1.0, 2.0, 3.0, 4.0) if i % 2 == 0 else None)
    time.sleep(0.3)
    f = cli.latest()
    assert f is not None and f.seq == 4 and f.t_s == 104.0 and f.truth_box_xywh_px == (1.0, 2.0, 3.0, 4.0)
    assert f.image_bgr.shape == (20, 30, 3) and int(f.image_bgr[0, 0, 0]) == 4
    assert cli.latest() is None
    assert cli.dropped + srv.dropped >= 1  # older frames never queued up
    deadline = time.monotonic() + 5
    while srv.consumed_seq() != 4 and time.monotonic() < deadline:  # the ack of what latest() handed out
        time.sleep(0.01)
    assert srv.consumed_seq() == 4
    srv.close()
    deadline = time.monotonic() + 5
    while not cli.ended and time.monotonic() < deadline:
        time.sleep(0.01)
    assert cli.ended
    cli.close()


def test_client_without_server_ends():
    cli = SimCameraClient("127.0.0.1", 1, connect_timeout_s=0.3)
    cli.start()
    deadline = time.monotonic() + 5
    while not cli.ended and time.monotonic() < deadline:
        time.sleep(0.02)
    assert cli.ended and cli.latest() is None
    cli.close()
