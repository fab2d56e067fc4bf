"""The stand-off regulator (companion.control.standoff): size filter, bounds on the approach."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import load_profile
from companion.control.sizefilter import LogSizeFilter
from companion.control.standoff import StandoffRegulator

IND = load_profile("indoor").controller.standoff
OUT = load_profile("outdoor").controller.standoff
# the stand-off push's bound is the mission's forward push, controller.pitch_accel_mps2
A_MAX = {id(IND): load_profile("indoor").controller.pitch_accel_mps2,
         id(OUT): load_profile("outdoor").controller.pitch_accel_mps2}


def _reg(cfg, a_max=None):
    return StandoffRegulator(cfg, 544, 520.0, a_max if a_max is not None else A_MAX.get(id(cfg), 5.0))


def test_log_size_filter_finds_the_growth_rate():
    """h grows 20 %/s (time to contact 5 s) under 2 px noise at 30 Hz: unbiased, bounded spread."""
    est = []
    for seed in range(20):
        f = LogSizeFilter(q=0.3)
        rng = np.random.default_rng(seed)
        for i in range(90):
            t = i / 30
            f.update(t, 60.0 * math.exp(0.2 * t) + rng.normal(0, 2.0), 2.0)
        est.append(f.x[1])
        assert abs(math.exp(f.x[0]) - 60.0 * math.exp(0.2 * 89 / 30)) < 5.0
    assert abs(np.mean(est) - 0.2) < 0.04 and np.std(est) < 0.12


def test_at_the_standoff_and_still_no_push():
    r = _reg(IND.model_copy(update={"accel_filter_s": 0.0}), A_MAX[id(IND)])
    a = 1.0
    for i in range(60):
        a, info = r.step(i / 100, IND.target_height_frac * 544, i // 3)
    assert abs(a) < 1e-6 and abs(info["standoff_rho"] - 1.0) < 1e-9


def test_reference_respects_time_to_contact_and_speed_bounds():
    for cfg in (IND, OUT):
        r = _reg(cfg)
        for h in (5.0, 20.0, 60.0, 150.0):
            r.reset()
            _, info = r.step(0.0, h, 0)
            assert info["eta_ref_1ps"] <= 1.0 / cfg.min_time_to_contact_s + 1e-12
            d_hat = 520.0 * cfg.assumed_target_height_m / h
            assert info["eta_ref_1ps"] * d_hat <= cfg.speed_max_mps + 1e-9  # closing speed bound


def test_approaching_too_fast_brakes():
    r = _reg(IND.model_copy(update={"accel_filter_s": 0.0}), A_MAX[id(IND)])
    a = None
    for i in range(90):  # 60 px growing 50 %/s: time to contact 2 s < 2.5 s
        t = i / 30
        a, info = r.step(t, 60.0 * math.exp(0.5 * t), i)
    assert info["eta_1ps"] > 0.4 and a < 0.0


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.5, 5000.0), min_size=1, max_size=20), st.sampled_from(["indoor", "outdoor"]))
def test_push_is_always_bounded_and_finite(heights, prof):
    cfg = IND if prof == "indoor" else OUT
    r = _reg(cfg)
    for i, h in enumerate(heights):
        a, info = r.step(i * 0.01, h, i // 2)
        assert math.isfinite(a) and abs(a) <= A_MAX[id(cfg)] + 1e-12


def test_ground_range_of_the_feet_on_flat_ground():
    """A point on the ground 6 m ahead, seen from 1.8 m up with the camera looking 8 deg down and
    the body level or pitched: the ray through its pixel meets the ground 6 m away."""
    from companion.frames import PinholeCamera, quat_from_euler_zyx, quat_to_rot
    from companion.control.standoff import ground_range_m

    cam = PinholeCamera(520.0, 520.0, 480.0, 272.0, 960, 544, -8.0)
    for pitch_deg in (-10.0, 0.0, 8.0):
        R = quat_to_rot(quat_from_euler_zyx(0.0, math.radians(pitch_deg), 0.3))
        feet = np.array([6.0 * math.cos(0.3), 6.0 * math.sin(0.3), 0.0])  # NED, yaw 0.3 rad
        uv = cam.project_ned(feet, np.array([0.0, 0.0, -1.8]), R)[0]
        assert math.isclose(ground_range_m(uv[0], uv[1], cam, R, 1.8), 6.0, rel_tol=1e-6)
    level = quat_to_rot(quat_from_euler_zyx(0.0, 0.0, 0.0))
    assert ground_range_m(480.0, 272.0 - 520.0 * math.tan(math.radians(7.0)), cam, level, 1.8) is None  # above 2 deg
    assert ground_range_m(480.0, 400.0, cam, level, None) is None


def test_ground_range_brakes_on_a_box_cut_short_never_pushes():
    """A box 20 % short (the head missed) at the stand-off reads far by its size: the push is a
    push without the ground range, none with it; a ground range farther than the size's changes nothing."""
    cfg = OUT.model_copy(update={"accel_filter_s": 0.0, "ground_range": True})
    d_star = 520.0 * cfg.assumed_target_height_m / (cfg.target_height_frac * 544)
    h_short = 0.8 * cfg.target_height_frac * 544
    a_size = a_ground = a_far = None
    for i in range(30):
        r_args = (i / 60, h_short, i)
        if i == 0:
            r0, r1, r2 = _reg(cfg.model_copy(update={"ground_range": False})), _reg(cfg), _reg(cfg)
        a_size, _ = r0.step(*r_args)
        a_ground, info = r1.step(*r_args, range_ground_m=d_star)
        a_far, info_far = r2.step(*r_args, range_ground_m=3.0 * d_star)
    assert a_size > 0.5 and abs(a_ground) < 0.05 and math.isclose(info["standoff_rho"], 1.0, rel_tol=1e-6)
    assert math.isclose(a_far, a_size, rel_tol=1e-9) and info_far["standoff_rho"] == info_far["standoff_rho_size"]


def test_ground_range_needs_a_prior_height():
    import pytest
    from companion.config import ProfileError

    with pytest.raises(ProfileError):
        load_profile("indoor").with_overrides({"controller.standoff.assumed_target_height_m": 0.0})


def test_the_size_filter_predicts_the_growth_the_push_builds():
    """Closing from rest at 2 m/s^2 on a target 1 m tall from 8 m: the growth rate with the
    commanded acceleration fed forward lags less than without."""
    errs = {}
    for ff in (False, True):
        cfg = IND.model_copy(update={"rate_process_noise": 0.03, "assumed_target_height_m": 1.0 if ff else 0.0,
                                     "ground_range": False})
        r = _reg(cfg)
        d, v, e = 8.0, 0.0, []
        for i in range(90):
            t = i / 60
            h = 520.0 * 1.0 / d
            _, info = r.step(t, h, i)
            r.observe_accel(t, 2.0)
            e.append(abs(info["eta_1ps"] - v / d))
            v += 2.0 / 60
            d -= v / 60
        errs[ff] = float(np.mean(e[30:]))
    assert errs[True] < 0.5 * errs[False]


def test_motion_range_of_a_static_target_from_our_travel_and_its_growth():
    """Flying 1 m/s towards a static target from 6 m, a box of a third of its height (h = f H / 3d)
    under 10 % noise: the fit reads the range now, not the size's 3x; standing still, or a box that
    keeps its size as we fly (the target moving with us), gives no reading."""
    from companion.control.ranging import MotionRange

    rng = np.random.default_rng(0)
    m, still, pursuit = MotionRange(3.0), MotionRange(3.0), MotionRange(3.0)
    for i in range(180):
        t = i / 60
        h = 520.0 * 1.0 / (6.0 - t) / 3.0
        m.add(t, t, h * (1.0 + 0.1 * rng.normal()))
        still.add(t, 0.0, h)
        pursuit.add(t, t, 520.0 / 6.0 / 3.0 * (1.0 + 0.1 * rng.normal()))
    assert abs(m.range_m(3.0) - 3.0) < 0.4
    assert math.isnan(still.range_m(0.0)) and math.isnan(pursuit.range_m(3.0))
    m.reset()
    assert math.isnan(m.range_m(3.0))


def test_motion_range_stops_the_approach_on_a_box_stuck_on_a_part():
    """Closing from twice the stand-off on a static target 1 m tall whose box is a third of its
    height (the tracker's scale stuck on a part), the vehicle flying the push it is commanded: by
    size alone the approach creeps on to well inside the stand-off; with the motion range it stops
    within 25 % of it."""
    cfg = IND.model_copy(update={"accel_filter_s": 0.0, "ground_range": False})
    d_star = 520.0 * cfg.assumed_target_height_m / (cfg.target_height_frac * 544)
    final = {}
    for on in (False, True):
        r = _reg(cfg.model_copy(update={"motion_range": on}))
        d, v = 2.0 * d_star, 0.0
        for i in range(60 * 30):
            t = i / 60
            a, _ = r.step(t, 520.0 * 1.0 / d / 3.0, i)
            r.observe_accel(t, a)
            v += a / 60
            d -= v / 60
        final[on] = d / d_star
    assert final[False] < 0.6 and 0.75 < final[True] < 1.25, final


def test_motion_range_needs_our_speed_and_a_prior_height():
    import pytest
    from companion.config import ProfileError

    prof = load_profile("indoor")
    assert prof.controller.standoff.motion_range
    with pytest.raises(ProfileError):
        prof.with_overrides({"controller.standoff.speed_model_leak_per_s": 0.0})


def _approach(r, d0_m, box, ground, velocity: bool, drag_per_s: float = 0.0, n: int = 60 * 30):
    """Fly the regulator's push at 60 Hz on a static target from d0_m: ``box(d)`` -> (h_px, w_px),
    ``ground(d)`` -> its ground range or None; ``velocity``: PX4's closing speed observed (else the
    regulator has its speed model alone); the vehicle's own drag ``drag_per_s``.  -> final d."""
    d, v = d0_m, 0.0
    for i in range(n):
        t = i / 60
        if velocity:
            r.observe_closing_speed(t, v)
        h, w = box(d)
        a, _ = r.step(t, h, i, w_px=w, range_ground_m=ground(d))
        r.observe_accel(t, a)
        v += (a - drag_per_s * v) / 60
        d -= v / 60
        assert d > 0.3, "flew into the target"
    return d


def test_the_motion_range_travels_by_pxs_velocity_not_the_speed_model():
    """A box stuck on a third of a static target, a vehicle with more drag than the speed model's
    leak (the model over-reads our speed and our travel, so the motion range reads long): with
    PX4's velocity the approach stops within 25 % of the stand-off, closer to it than on the model."""
    cfg = IND.model_copy(update={"accel_filter_s": 0.0, "ground_range": False, "carry_ground_range": False})
    d_star = 520.0 * cfg.assumed_target_height_m / (cfg.target_height_frac * 544)
    part = (lambda d: (520.0 / d / 3.0, None))
    final = {v: _approach(_reg(cfg), 2.0 * d_star, part, lambda d: None, v, drag_per_s=0.6) / d_star
             for v in (False, True)}
    assert 0.75 < final[True] < 1.25 and abs(final[True] - 1.0) < abs(final[False] - 1.0), final


def test_carried_range_of_a_static_target_from_earlier_readings():
    """Ground readings (5 % noise, one 0.2 s outlier at half the range) while flying 1 m/s from
    8 m, then none: the carried range keeps reading the range now from our travel alone."""
    from companion.control.ranging import CarriedRange

    rng = np.random.default_rng(1)
    c = CarriedRange(3.0)
    for i in range(300):  # 5 s at 60 Hz
        t = i / 60
        d = 8.0 - t
        c.add(t, t, 0.5 * d if 120 <= i < 132 else d * (1.0 + 0.05 * rng.normal()))
    assert abs(c.range_m(6.0) - 2.0) < 0.25 and math.isnan(CarriedRange(3.0).range_m(0.0))
    c.reset()
    assert math.isnan(c.range_m(6.0))


def test_carried_range_stops_the_approach_when_the_box_stops_ranging():
    """The box holds the whole target (its bottom on the floor: ground range) until 1.6 x the
    stand-off, then its scale freezes on a part (no growth, its bottom reading ever farther): every
    live reading says "far" and the approach goes on into the target; the range carried from the
    earlier ground readings stops it within 25 % of the stand-off."""
    cfg = IND.model_copy(update={"accel_filter_s": 0.0})
    d_star = 520.0 * cfg.assumed_target_height_m / (cfg.target_height_frac * 544)
    d_freeze = 1.6 * d_star

    def box(d):
        h = 520.0 / max(d, d_freeze)
        return h, 0.5 * h

    def ground(d):
        return d if d > d_freeze else 2.0 * d_freeze

    import pytest

    with pytest.raises(AssertionError, match="flew into"):
        _approach(_reg(cfg.model_copy(update={"carry_ground_range": False})), 3.0 * d_star, box, ground, True)
    assert 0.75 < _approach(_reg(cfg), 3.0 * d_star, box, ground, True) / d_star < 1.25


def test_a_part_box_held_is_followed_with_a_carried_range():
    """The box holds the whole target (aspect 2) until 2 x the stand-off, then a square part of it
    for good: braking on the part (a vehicle with drag) stops short for the rest of the flight; with the range carried
    from the whole box's ground readings the part is followed after aspect_ref_s and the approach
    stops within 25 % of the stand-off."""
    cfg = IND.model_copy(update={"accel_filter_s": 0.0})
    d_star = 520.0 * cfg.assumed_target_height_m / (cfg.target_height_frac * 544)
    d_part = 2.0 * d_star
    state = {"part": False}

    def box(d):
        state["part"] = state["part"] or d < d_part
        h = 520.0 / d
        return (0.4 * h, 0.4 * h) if state["part"] else (h, 0.5 * h)

    def ground(d):
        return None if state["part"] else d

    final = {}
    for carry in (False, True):
        state["part"] = False
        final[carry] = _approach(_reg(cfg.model_copy(update={"carry_ground_range": carry})), 4.0 * d_star, box,
                                 ground, True, drag_per_s=0.6) / d_star
    assert final[False] > 1.6 and 0.75 < final[True] < 1.25, final
