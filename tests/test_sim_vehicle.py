"""The rotorpy vehicle under the PX4 emulation's attitude loop: step response, hover, ground, frames."""

import math

import numpy as np
import pytest

pytest.importorskip("rotorpy")

from companion.frames import euler_zyx_from_quat, quat_from_euler_zyx  # noqa: E402
from companion.sim.px4.attitude import px4_rate_setpoint  # noqa: E402
from companion.sim.vehicle.rotorpy_body import RotorpyVehicle, make  # noqa: E402

DT = 0.005


def att_step(v, q_sp, thrust):
    """One physics step with PX4's attitude controller closing the loop (what the emulation does)."""
    return v.step(DT, px4_rate_setpoint(v.state().q_frd_to_ned, q_sp), thrust)


def _roll_step_response(axis: str, step_deg: float = 10.0, n: int = 120):
    v = RotorpyVehicle()
    a = math.radians(step_deg)
    q_sp = quat_from_euler_zyx(a, 0, 0) if axis == "roll" else quat_from_euler_zyx(0, a, 0)
    out = []
    for _ in range(n):
        s = att_step(v, q_sp, v.hover_thrust_01)
        r, p, _y = euler_zyx_from_quat(s.q_frd_to_ned)
        out.append(math.degrees(r if axis == "roll" else p))
    return np.array(out)


@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_attitude_step_reaches_63_percent_in_px4_time(axis):
    resp = _roll_step_response(axis)
    i63 = int(np.argmax(resp >= 6.3))
    assert resp[i63] >= 6.3
    t63 = (i63 + 1) * DT
    assert 0.1 <= t63 <= 0.25, t63
    assert resp.max() < 11.0  # no large overshoot
    assert abs(resp[-1] - 10.0) < 0.5


def test_rate_limit_and_yaw_deweighting():
    q = np.array([1.0, 0, 0, 0])
    big = quat_from_euler_zyx(math.radians(80), 0, 0)
    r = px4_rate_setpoint(q, big)
    assert r[0] == pytest.approx(math.radians(220.0))
    yaw = quat_from_euler_zyx(0, 0, math.radians(10))
    ry = px4_rate_setpoint(q, yaw)
    # yaw error de-weighted by 0.4 then P = 2.8: 2 sin(0.4 * 5 deg) * 2.8
    assert ry[2] == pytest.approx(2 * math.sin(0.4 * math.radians(5)) * 2.8, rel=1e-6)
    assert abs(ry[0]) < 1e-9 and abs(ry[1]) < 1e-9


@pytest.mark.parametrize("name", ["indoor", "outdoor"])
def test_hover_at_the_profiles_hover_thrust_holds_altitude(name):
    from companion.config import load_profile

    prof = load_profile(name)
    hover = prof.sim.hover_thrust_01  # the simulated airframe's (its PX4's MPC_THR_HOVER)
    v = make({"position_ned_m": [0, 0, -1.7], "physics_dt_s": DT, "profile": prof})
    assert v.hover_thrust_01 == hover and v.mass_kg == prof.controller.mass_kg
    level = np.array([1.0, 0, 0, 0])
    zs = [att_step(v, level, hover).position_ned_m[2] for _ in range(int(5.0 / DT))]
    assert max(abs(z + 1.7) for z in zs) < 0.2
    s = v.state()
    assert s.specific_force_frd_mps2[2] == pytest.approx(-9.81, abs=0.05)
    assert not s.crashed


def test_roll_right_accelerates_east_and_body_rates_are_frd():
    v = RotorpyVehicle()
    q_sp = quat_from_euler_zyx(math.radians(10), 0, 0)
    s = att_step(v, q_sp, 0.5)
    assert s.omega_frd_radps[0] > 0  # rolling right = positive p in FRD
    for _ in range(200):
        s = att_step(v, q_sp, 0.5)
    assert s.velocity_ned_mps[1] > 0.5  # east
    assert s.position_ned_m[2] > -1.7  # lost altitude (tilted at hover thrust): NED z grows


def test_falling_into_the_ground_is_a_crash_and_stays_one():
    v = RotorpyVehicle(position_ned_m=(0, 0, -1.0))
    level = np.array([1.0, 0, 0, 0])
    s = None
    for _ in range(400):
        s = att_step(v, level, 0.0)
    assert s.crashed and s.on_ground
    assert s.position_ned_m[2] == pytest.approx(0.0, abs=1e-6)
    for _ in range(100):
        s = att_step(v, level, 0.9)  # full thrust does not lift a wreck
    assert s.crashed and s.position_ned_m[2] == pytest.approx(0.0, abs=1e-6)


def test_gentle_landing_is_not_a_crash():
    v = RotorpyVehicle(position_ned_m=(0, 0, -0.3))
    level = np.array([1.0, 0, 0, 0])
    for _ in range(600):
        s = att_step(v, level, 0.45)
    assert s.on_ground and not s.crashed


def test_measured_state_has_the_profile_noise():
    v = RotorpyVehicle(gyro_noise_radps=0.01, accel_noise_mps2=0.1, attitude_noise_rad=0.0, seed=3)
    g = np.array([v.measured().omega_frd_radps for _ in range(2000)])
    assert g.std(axis=0) == pytest.approx([0.01] * 3, rel=0.15)
    assert np.all(v.state().omega_frd_radps == 0.0)


def test_a_wreck_falls_to_the_ground():
    v = RotorpyVehicle(position_ned_m=(0, 0, -2.0))
    v.crash("collided with wall")
    for _ in range(200):  # 1 s: a 2 m fall takes 0.64 s
        s = att_step(v, np.array([1.0, 0, 0, 0]), 0.9)
    assert s.crashed and s.on_ground and s.position_ned_m[2] == pytest.approx(0.0, abs=1e-9)


def test_state_flags_are_plain_bools():
    v = RotorpyVehicle(position_ned_m=(0, 0, -0.5))
    v.crash("test")
    s = att_step(v, np.array([1.0, 0, 0, 0]), 0.0)
    assert type(s.crashed) is bool and type(s.on_ground) is bool


def test_the_fast_attitude_law_is_the_readable_one():
    from companion.sim.px4.attitude import px4_rate_setpoint_reference

    rng = np.random.default_rng(7)
    for i in range(3000):
        q = quat_from_euler_zyx(*rng.uniform(-1.5, 1.5, 3))
        qs = q.copy() if i % 50 == 0 else quat_from_euler_zyx(*rng.uniform(-3.0, 3.0, 3))
        if i % 7 == 0:
            qs = -qs  # the same attitude, the other sign
        assert np.allclose(px4_rate_setpoint(q, qs), px4_rate_setpoint_reference(q, qs), rtol=0, atol=1e-12)
