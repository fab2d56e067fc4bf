"""report.json arithmetic: offboard share of the flight window, IoU, tracked frames, distances."""

import json

import pytest

from companion.sim.report import FlightRecord, build_report, iou, offboard_fraction


def test_iou():
    assert iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert iou((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    assert iou((0, 0, 10, 10), (20, 20, 5, 5)) == 0.0


def test_offboard_fraction_counts_only_the_window():
    modes = [{"t_s": 10.0, "from": "POSCTL", "to": "OFFBOARD"}, {"t_s": 18.0, "from": "OFFBOARD", "to": "HOLD"},
             {"t_s": 19.0, "from": "HOLD", "to": "OFFBOARD"}]
    assert offboard_fraction(modes, "POSCTL", 10.0, 20.0) == pytest.approx(0.9)
    assert offboard_fraction(modes, "POSCTL", 0.0, 10.0) == 0.0


def test_build_report_from_logs(tmp_path):
    px4, truth = tmp_path / "px4.jsonl", tmp_path / "truth.jsonl"
    rows = [{"kind": "start", "t_s": 0.0, "mode": "POSCTL"}, {"kind": "mode", "t_s": 1.0, "from": "POSCTL", "to": "OFFBOARD"}]
    rows += [{"kind": "setpoint", "t_s": 1.0 + 0.01 * i} for i in range(500)]
    px4.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    tr = []
    for i in range(60):
        t = 1.0 + 0.1 * i
        tr.append({"kind": "truth", "t_s": t, "t_world": t - 1, "mode": "OFFBOARD", "pos": [t, 0, -1.5], "vel": [1, 0, 0],
                   "q": [1, 0, 0, 0], "omega": [0, 0, 0], "crashed": False, "on_ground": False,
                   "target_pos": [10, 0, -0.9], "target_speed": 0.0, "collision": None})
        tr.append({"kind": "frame", "seq": i, "t_s": t, "t_world": t - 1, "truth": [100, 100, 20, 40] if i % 10 else None,
                   "in_image": None, "visible": 1.0, "render_ms": 5.0})
    truth.write_text("\n".join(json.dumps(r) for r in tr) + "\n")
    rec = FlightRecord(prompt_t_s=0.5, engaged_t_s=1.0, end_t_s=6.0)
    rec.processed = [(1.0 + 0.1 * i, i, [100, 100, 20, 40] if i % 10 else None, 3) for i in range(50)]
    rec.estimates = [(1.0 + 0.1 * i, "tracking", [100, 100, 20, 40] if i < 25 else [300, 300, 20, 40], i) for i in range(50)]
    rep = build_report(scenario="corridor", profile="indoor", seed=3, px4_log=px4, truth_log=truth, rec=rec,
                       camera_wh=(960, 544), principal_px=(480.0, 272.0), perception="oracle", wall_time_s=9.0,
                       app_end_state="DONE")
    assert rep["engaged"] and rep["duration_s"] == pytest.approx(5.0)
    assert rep["offboard_time_fraction"] == pytest.approx(1.0)
    assert rep["setpoint_rate_hz_median"] == pytest.approx(100.0, rel=1e-3)
    assert rep["target_in_view_fraction"] == pytest.approx(0.9, abs=0.02)
    assert rep["tracked_fraction"] == pytest.approx(0.5, abs=0.05)
    assert rep["distance_m_initial"] == pytest.approx((81 + 0.36) ** 0.5, abs=0.01)
    assert not rep["collided"] and rep["frames_processed"] == 50


def _logs(tmp_path, truth_of_frame, n=60):
    px4, truth = tmp_path / "px4.jsonl", tmp_path / "truth.jsonl"
    px4.write_text(json.dumps({"kind": "start", "t_s": 0.0, "mode": "OFFBOARD"}) + "\n")
    tr = []
    for i in range(n):
        t = 1.0 + 0.1 * i
        tr.append({"kind": "truth", "t_s": t, "mode": "OFFBOARD", "pos": [0, 0, -1.5], "vel": [0, 0, 0],
                   "crashed": False, "target_pos": [10, 0, -0.9], "target_speed": 0.0, "collision": None})
        tr.append({"kind": "frame", "seq": i, "t_s": t, "truth": truth_of_frame(i)})
    truth.write_text("\n".join(json.dumps(r) for r in tr) + "\n")
    return px4, truth


def _report(px4, truth, rec):
    return build_report(scenario="occlusion", profile="outdoor", seed=1, px4_log=px4, truth_log=truth, rec=rec,
                        camera_wh=(960, 544), principal_px=(480.0, 272.0), perception="pipeline", wall_time_s=1.0,
                        app_end_state="DONE")


def test_false_tracking_and_reacquisition(tmp_path):
    """Frames 20-29 hidden; the app keeps 'tracking' a box elsewhere on 20-24 (false tracking: hidden
    counts as IoU 0; so does a box far from the true one on 40-41), coasts on 25-32, and is tracking
    the target again from frame 33: re-acquired 0.3 s after its reappearance at frame 30."""
    box, far = [100, 100, 20, 40], [600, 300, 20, 40]
    vis = lambda i: None if 20 <= i < 30 else box  # noqa: E731
    px4, truth = _logs(tmp_path, vis)
    rec = FlightRecord(prompt_t_s=0.5, engaged_t_s=1.0, end_t_s=6.9)
    rec.processed = [(1.0 + 0.1 * i, i, vis(i), 3) for i in range(60)]

    def est(i):
        if 20 <= i < 25 or i in (40, 41):
            return "tracking", far
        return ("coasting", far) if 25 <= i < 33 else ("tracking", box)

    rec.estimates = [(1.0 + 0.1 * i, *est(i), i) for i in range(60)]
    rep = _report(px4, truth, rec)
    assert rep["false_tracking_fraction"] == pytest.approx(7 / 60, abs=1e-4)
    assert rep["reacquisitions"] == [{"t_s": pytest.approx(3.0), "after_s": pytest.approx(0.3)}]
    assert rep["reacquired_after_s"] == pytest.approx(0.3)


def test_reacquisition_never_and_none(tmp_path):
    box = [100, 100, 20, 40]
    vis = lambda i: None if 20 <= i < 30 else box  # noqa: E731
    px4, truth = _logs(tmp_path, vis)
    rec = FlightRecord(prompt_t_s=0.5, engaged_t_s=1.0, end_t_s=6.9)
    rec.processed = [(1.0 + 0.1 * i, i, vis(i), 3) for i in range(60)]
    rec.estimates = [(1.0 + 0.1 * i, "tracking" if i < 20 else "lost", box, i) for i in range(60)]
    rep = _report(px4, truth, rec)
    assert rep["reacquisitions"][0]["after_s"] is None  # never: counted until the window's end
    assert rep["reacquired_after_s"] == pytest.approx(6.9 - 4.0)
    assert rep["false_tracking_fraction"] == 0.0
    px4, truth = _logs(tmp_path, lambda i: box)  # always in view: nothing to re-acquire
    rep = _report(px4, truth, rec)
    assert rep["reacquired_after_s"] is None and rep["reacquisitions"] == []
