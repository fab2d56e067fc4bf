"""The stand-off regulator (companion.control.standoff): size filter, bounds on the approach."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import load_profile
from companion.control.standoff import LogSizeFilter, StandoffRegulator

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
