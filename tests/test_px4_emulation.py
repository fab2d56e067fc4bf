"""The PX4 emulation as a library (no sockets, time as an argument): PX4's offboard rules, the
failsafe its parameter table selects, arming, and the direct link the lockstep simulator uses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.clock import SimClock
from companion.config import load_profile
from companion.messages import AttitudeThrust
from companion.sim.px4.direct import DirectLink
from companion.sim.px4.emulator import ACCEPTED, DENIED, UNSUPPORTED, Px4Emulator, SensorNoise, mode_from_custom
from companion.sim.px4.params import SPECS, ParamTable
from companion.sim.vehicle.point_mass import PointMassVehicle

LEVEL = [1.0, 0.0, 0.0, 0.0]


def emu(**kw):
    log = []
    e = Px4Emulator(PointMassVehicle(position_ned_m=(0, 0, -2.0)), log=log.append, **kw)
    return e, log


def stream(e, t0, seconds, hz=50.0):
    t = t0
    for _ in range(int(seconds * hz)):
        e.receive_setpoint(t, LEVEL, 0.5)
        e.physics(1 / hz, t)
        t += 1 / hz
    return t


def test_offboard_needs_a_stream_of_more_than_a_second():
    e, log = emu()
    assert e.request_mode("OFFBOARD", 0.0) == DENIED  # nothing streamed
    t = stream(e, 0.0, 0.5)
    assert e.request_mode("OFFBOARD", t) == DENIED
    t = stream(e, t, 0.7)
    assert e.request_mode("OFFBOARD", t) == ACCEPTED and e.mode == "OFFBOARD"
    assert [r["to"] for r in log if r["kind"] == "mode"] == ["OFFBOARD"]
    e.refuse_offboard = True
    e.set_mode("POSCTL", "pilot", t)
    assert e.request_mode("OFFBOARD", t) == DENIED


@pytest.mark.parametrize("action,mode", [(0, "POSCTL"), (1, "ALTCTL"), (4, "LAND"), (5, "HOLD")])
def test_offboard_loss_fails_safe_to_the_parameters_action(action, mode):
    e, log = emu(params=ParamTable({"COM_OF_LOSS_T": 0.3, "COM_OBL_RC_ACT": action}))
    t = stream(e, 0.0, 1.2)
    assert e.request_mode("OFFBOARD", t) == ACCEPTED
    e.check_offboard_loss(t + 0.25)
    assert e.mode == "OFFBOARD"
    e.check_offboard_loss(t + 0.35)
    assert e.mode == mode and log[-1]["reason"] == "failsafe"


def test_a_non_finite_setpoint_is_dropped_and_is_no_signal():
    e, log = emu()
    assert not e.receive_setpoint(0.0, [math.nan, 0, 0, 0], 0.5)
    assert not e.receive_setpoint(0.0, LEVEL, math.inf)
    assert e.setpoints_received == 0 and e.last_sp_t is None
    assert [r["kind"] for r in log] == ["setpoint_dropped", "setpoint_dropped"]


def test_arming_and_landing():
    e, _ = emu(start_armed=False)
    assert e.request_arm(True) == ACCEPTED and e.armed
    assert e.request_arm(False) == DENIED  # in the air
    assert e.request_arm(False, forced=True) == ACCEPTED and not e.armed
    e.request_arm(True)
    e.set_mode("LAND", "command", 0.0)
    t = 0.0
    while e.armed and t < 20.0:
        t += 0.01
        e.physics(0.01, t)
    assert not e.armed and e.mode == "HOLD" and e.vehicle.state().on_ground


def test_param_table_is_ordered_clamped_and_known_only():
    p = ParamTable()
    assert p.names() == list(SPECS) and len(p) == len(SPECS) and p.index("MPC_THR_HOVER") == list(SPECS).index("MPC_THR_HOVER")
    assert p.set("MPC_THR_HOVER", 0.95) == 0.8  # PX4's range
    assert p.set("COM_OBL_RC_ACT", 4.4) == 4.0  # INT32
    with pytest.raises(KeyError):
        p.set("NOT_A_PARAM", 1.0)
    assert mode_from_custom(6 << 16) == "OFFBOARD" and mode_from_custom(4 << 16 | 3 << 24) == "HOLD"
    assert mode_from_custom(99 << 16) is None


def test_the_hover_thrust_parameter_holds_altitude():
    e, _ = emu(params=ParamTable({"MPC_THR_HOVER": 0.5}))  # the point mass hovers at 0.5
    t = 0.0
    for _ in range(300):
        t += 0.01
        e.physics(0.01, t)  # POSCTL: the emulation's own position hold
    assert e.vehicle.state().position_ned_m[2] == pytest.approx(-2.0, abs=0.05)


def test_direct_link_on_simulated_time():
    prof = load_profile("indoor")
    clock = SimClock()
    e, _ = emu(noise=SensorNoise(gyro_radps=0.01), seed=3)
    link = DirectLink(e, prof.link, clock)
    assert link.imu() is None and "no attitude" in link.telemetry_problem(0.0)
    link.publish(e.measure(0.0))
    assert link.telemetry_problem(0.0) is None and link.imu().t_s == 0.0
    clock.advance_to(prof.link.telemetry_stale_s + 0.01)
    assert "stale" in link.telemetry_problem(clock.now())
    cmd = AttitudeThrust(clock.now(), np.array(LEVEL), 0.5)
    assert not link.send_attitude(cmd)  # not commanding
    link.enable_commanding()
    assert link.send_attitude(cmd) and link.sent == 1 and link.last_sent_t_s == clock.now()
    assert e.last_sp_t == clock.now()
    assert link.flight_mode == "POSCTL" and link.flight_mode_h.t_s == clock.now()
    res = link.start_offboard()
    assert not res.ok and res.reason == "COMMAND_DENIED"
    res = link.stop_offboard()
    assert res.ok and link.flight_mode == "HOLD" and not link.commanding
    link.close()
    assert not link.connected and not link.start_offboard().ok
    assert UNSUPPORTED == e.request_mode(None, 0.0)
