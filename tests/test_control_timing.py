"""Rate- and latency-aware bounds (companion.control.timing): measured online, and a slow computer
makes a slow, soft controller (unit level and a lockstep flight at 7 frames/s, 0.15 s latency)."""

import math

import numpy as np
import pytest

from companion.config import load_profile
from companion.control import VisualController
from companion.control.timing import PerceptionTiming, delay_scale
from companion.frames import PinholeCamera
from companion.messages import ImuSample, TargetEstimate, TrackState

IND = load_profile("indoor").with_overrides({"controller.hover_thrust_01": 0.5})  # no PX4 to read it from


def test_delay_scale():
    assert delay_scale(None, None, 0.1, 0.25) == (None, 1.0)  # unmeasured: the profile's assumption
    tau, s = delay_scale(60.0, 1 / 60, 0.1, 0.25)  # the paper's camera
    assert tau == pytest.approx(0.025) and s == 1.0
    tau, s = delay_scale(7.0, 0.15, 0.1, 0.25)  # this host in real time
    assert tau == pytest.approx(0.15 + 0.5 / 7) and s == pytest.approx(0.1 / tau)
    assert delay_scale(1.0, 2.0, 0.1, 0.25)[1] == 0.25  # never below scale_min


def test_rate_and_latency_are_measured_from_new_measurements_only():
    t = PerceptionTiming(0.1, 0.25, 0.5)
    for k in range(100):  # 10 Hz frames, each reaching the 100 Hz controller 0.12 s later
        frame_t = 0.1 * k
        for j in range(10):
            now = frame_t + 0.12 + 0.01 * j
            t.observe(now, k, frame_t)  # the same measurement seen again: no new sample
    b = t.bounds()
    assert b.rate_hz == pytest.approx(10.0, rel=1e-6) and b.latency_s == pytest.approx(0.12, abs=1e-9)
    assert b.delay_s == pytest.approx(0.17) and b.scale == pytest.approx(0.1 / 0.17)
    t.observe(100.0, 1000, 99.0)  # a 1 s+ gap (coasting) is no rate sample
    assert t.bounds().rate_hz == pytest.approx(10.0, rel=1e-6)


def _est(t, seq, frame_t, h=40.0):
    box = np.array([480 - 15, 272 - h / 2, 30, h])
    return TargetEstimate(t, TrackState.TRACKING, box, np.zeros(2), score=5.0, measured_box_xywh_px=box,
                          frame_seq=seq, since_update_s=t - frame_t)


@pytest.mark.parametrize("rate_hz,latency_s", [(60.0, 1 / 60), (7.0, 0.15)])
def test_controller_scales_gains_push_and_closing_speed(rate_hz, latency_s):
    cam = PinholeCamera.from_config(IND.camera)
    c = VisualController(IND.controller, cam)
    cmd = None
    for i in range(300):  # 3 s at 100 Hz on a far (small) box: full push
        t = 0.01 * i
        k = math.floor(max(t - latency_s, 0.0) * rate_hz)
        cmd = c.step(_est(t, k, k / rate_hz), ImuSample(t, np.zeros(3), np.array([1.0, 0, 0, 0])), t)
    i = cmd.info
    tau = latency_s + 0.5 / rate_hz
    s = min(1.0, IND.controller.timing.delay_tolerated_s / tau)
    assert i["timing_rate_hz"] == pytest.approx(rate_hz, rel=0.05)
    assert i["timing_scale"] == pytest.approx(s, rel=0.1)
    assert i["push_bound_mps2"] == pytest.approx(IND.controller.pitch_accel_mps2 * i["timing_scale"])
    assert i["closing_speed_bound_mps"] == pytest.approx(IND.controller.standoff.speed_max_mps * i["timing_scale"])
    assert i["a_bar_mps2"] <= i["push_bound_mps2"] + 1e-9
    assert c.gains.kp_phi == IND.controller.kp_phi  # the profile's gains stay; the scaled ones fly


@pytest.mark.slow
def test_a_slow_computer_makes_a_slow_drone_in_lockstep(tmp_path):
    """corridor, the true box, 7 frames/s and 0.12 s latency (this host in real time): the report
    shows the bounds the controller set from what it measured, and the approach is slower than
    with the paper's 60 Hz camera; no collision."""
    from companion.sim.drivers.fly import fly

    kw = dict(width=480, height=272, video=False, perception="oracle", echo=lambda *a: None, duration_s=15.0)
    fast = fly(None, "corridor", 0, out_dir=tmp_path / "fast", **kw)
    slow = fly(None, "corridor", 0, out_dir=tmp_path / "slow",
               overrides={"camera.rate_hz": 7.0, "sim.perception_latency_s": 0.12}, **kw)
    fb, sb = fast["controller_bounds"], slow["controller_bounds"]
    assert fb["scale_min"] == 1.0 and fb["perception_rate_hz_median"] == pytest.approx(60.0, rel=0.05)
    assert sb["perception_rate_hz_median"] == pytest.approx(7.0, rel=0.1)
    assert 0.12 <= sb["perception_latency_s_median"] < 0.135  # (+ up to one control tick)
    assert sb["scale_median"] < 0.55 and sb["closing_speed_bound_mps_median"] < 0.55 * 1.5
    assert not slow["collided"] and not slow["crashed"]
    assert slow["speed_mps_max"] < fast["speed_mps_max"]
