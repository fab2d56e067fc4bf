"""COASTING's advance bound (companion/control/coast.py): no advance past the stand-off from the
last range reading, whatever speed the drone carries into the coast."""

import math

import numpy as np
import pytest

from companion.config import ProfileError, load_profile
from companion.control import VisualController
from companion.control.coast import advance_accel_bound
from companion.frames import PinholeCamera, quat_from_euler_zyx
from companion.messages import ImuSample, TargetEstimate, TrackState

OUT = load_profile("outdoor").with_overrides({"controller.hover_thrust_01": 0.5})  # no PX4 to read it from
CAM = PinholeCamera.from_config(OUT.camera)
H_STAR = OUT.controller.standoff.target_height_frac * CAM.height_px


def _fly(gap_m, v0_mps, brake, a_max, n=600, dt=0.01):
    """A point mass pushed at min(bound, a_max), never below -a_max: (position, speed) at the end."""
    s, v = 0.0, v0_mps
    for _ in range(n):
        a = min(max(advance_accel_bound(gap_m - s, v, brake), -a_max), a_max)
        v += a * dt
        s += v * dt
    return s, v


@pytest.mark.parametrize("gap_m, v0_mps", [(0.5, 3.0), (3.0, 3.0), (6.0, 1.0), (0.0, 2.0), (2.0, 0.0)])
def test_the_bound_stops_within_the_gap_or_the_shortest_stop_and_never_backs_off(gap_m, v0_mps):
    brake, a_max = 2.5, 5.0
    s, v = _fly(gap_m, v0_mps, brake, a_max)
    # the gap (or the hardest stop from v0, if longer) plus the speed loop's lag behind the curve
    assert s <= max(gap_m, v0_mps**2 / (2 * a_max)) + 0.4
    assert abs(v) < 0.05 and s >= -0.05  # at rest, and not behind where the coast began


def est(t, h, state=TrackState.TRACKING, since=0.0, seq=1):
    box = np.array([CAM.cx_px - 0.15 * h, CAM.cy_px - 0.5 * h, 0.3 * h, h])
    return TargetEstimate(t, state, box, np.zeros(2), score=5.0, measured_box_xywh_px=box, frame_seq=seq,
                          since_update_s=since)


def _coast_pushes(brake, h_px, v_north_mps):
    """Track a still box of height h for 1 s, then coast 1 s flying north (at the box) at v."""
    cfg = OUT.controller.model_copy(update={"standoff": OUT.controller.standoff.model_copy(
        update={"coast_brake_accel_mps2": brake})})
    c = VisualController(cfg, CAM)
    q = quat_from_euler_zyx(0.0, 0.0, 0.0)
    for i in range(100):
        t = i * 0.01
        c.step(est(t, h_px, seq=i // 2), ImuSample(t, np.zeros(3), q, vx_ned_mps=0.0, vy_ned_mps=0.0), t)
    out = []
    for i in range(1, 100):
        t = 1.0 + i * 0.01
        cmd = c.step(est(t, h_px, TrackState.COASTING, since=i * 0.01, seq=49),
                     ImuSample(t, np.zeros(3), q, vx_ned_mps=v_north_mps, vy_ned_mps=0.0), t)
        out.append(cmd.info["a_bar_mps2"])
    return np.array(out)


def test_coasting_at_the_standoff_brakes_the_speed_carried_in():
    """At the stand-off (h = h*) and 3 m/s towards the target: the bound brakes; off, the faded
    push (about zero there) lets the drone fly on."""
    on, off = _coast_pushes(2.5, H_STAR, 3.0), _coast_pushes(0.0, H_STAR, 3.0)
    assert np.all(on < -2.5) and np.all(on >= -OUT.controller.pitch_accel_mps2 - 1e-9)
    assert np.all(np.abs(off) < 0.1)


def test_coasting_far_beyond_the_standoff_is_the_faded_push():
    """Twice the stand-off away, coming slowly: the gap is metres, the bound does not bite."""
    on, off = _coast_pushes(2.5, 0.5 * H_STAR, 0.5), _coast_pushes(0.0, 0.5 * H_STAR, 0.5)
    assert np.allclose(on, off) and off[0] > 0.0


def test_the_field_needs_metres_and_fits_in_the_push_bound():
    with pytest.raises(ProfileError):  # no prior height: the ranges are in units of the stand-off
        OUT.with_overrides({"controller.standoff.assumed_target_height_m": 0.0,
                            "controller.standoff.ground_range": False})
    with pytest.raises(ProfileError):  # a stop planned harder than the push may ask for
        OUT.with_overrides({"controller.standoff.coast_brake_accel_mps2": OUT.controller.pitch_accel_mps2 + 0.5})
    with pytest.raises(ProfileError):  # paper mode reads no range
        load_profile("indoor").with_overrides({"controller.mode": "paper",
                                               "controller.standoff.coast_brake_accel_mps2": 0.2})
    assert math.isclose(OUT.controller.standoff.coast_brake_accel_mps2, 2.5)
