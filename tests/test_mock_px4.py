"""The mock PX4 itself, spoken to with pymavlink (no MAVSDK): PX4's offboard rules and commands."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from px4mock import MockPx4Process, free_udp_port  # noqa: E402

m = mavutil.mavlink
pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def peer(tmp_path):
    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=195, dialect="common")
    mock = MockPx4Process(port, tmp_path / "log.jsonl", "--offboard-loss-timeout", "0.3",
                          "--offboard-loss-action", "position")
    hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
    assert hb is not None
    yield gcs, mock, hb
    mock.stop()
    gcs.close()


def cmd(gcs, command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    gcs.mav.command_long_send(1, 1, command, 0, *p)
    t_end = time.monotonic() + 3
    while time.monotonic() < t_end:
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if ack is not None and ack.command == command:
            return ack.result
    raise AssertionError(f"no ACK for {command}")


def offboard(gcs):
    return cmd(gcs, m.MAV_CMD_DO_SET_MODE, 1, 6, 0)


def sp(gcs, thrust=0.5):
    gcs.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, thrust)


def stream(gcs, seconds: float, period_s: float = 0.05) -> None:
    """Setpoints at 20 Hz, reading (and dropping) telemetry meanwhile: an unread UDP socket fills
    its receive buffer with ~250 small datagrams/s and the kernel then drops the next ACK."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        sp(gcs)
        t_next = time.monotonic() + period_s
        while time.monotonic() < t_next:
            if gcs.recv_match(blocking=True, timeout=0.01) is None:
                continue


def test_identity_and_rates(peer):
    gcs, mock, hb = peer
    assert hb.autopilot == m.MAV_AUTOPILOT_PX4 and hb.type == m.MAV_TYPE_QUADROTOR
    assert hb.base_mode & m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == 3 << 16  # POSCTL
    assert cmd(gcs, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 5000) == m.MAV_RESULT_ACCEPTED
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < 1.0:
        if gcs.recv_match(type="ATTITUDE_QUATERNION", blocking=True, timeout=0.1) is not None:
            n += 1
    assert n >= 120  # asked for 200 Hz; a loaded host still delivers most of them
    imu = gcs.recv_match(type="HIGHRES_IMU", blocking=True, timeout=2)
    assert imu is not None and abs(imu.zacc + 9.81) < 0.5  # hovering: specific force up
    assert cmd(gcs, m.MAV_CMD_REQUEST_MESSAGE, 148) == m.MAV_RESULT_UNSUPPORTED  # AUTOPILOT_VERSION
    assert cmd(gcs, 31337) == m.MAV_RESULT_UNSUPPORTED


def test_offboard_needs_a_stream_then_fails_safe_to_the_configured_action(peer):
    gcs, mock, _ = peer
    assert offboard(gcs) == m.MAV_RESULT_DENIED  # no setpoints at all
    stream(gcs, 0.25)  # not yet > 1 s of stream
    assert offboard(gcs) == m.MAV_RESULT_DENIED
    stream(gcs, 1.2)
    assert offboard(gcs) == m.MAV_RESULT_ACCEPTED
    assert mock.control(cmd="state")["mode"] in ("OFFBOARD", "POSCTL")  # may already have failed safe
    time.sleep(0.8)  # stop streaming: COM_OF_LOSS_T = 0.3 s, action position
    st = mock.control(cmd="state")
    assert st["mode"] == "POSCTL"
    fs = [r for r in mock.mode_changes() if r["reason"] == "failsafe"]
    assert fs and fs[0]["from"] == "OFFBOARD" and fs[0]["to"] == "POSCTL"
    logged = mock.setpoints()
    assert len(logged) >= 25 and all(r["mode"] == "POSCTL" for r in logged[:5]) and logged[0]["q"] == [1.0, 0.0, 0.0, 0.0] and logged[0]["thrust"] == 0.5


def test_hold_arm_and_control_channel(peer):
    gcs, mock, _ = peer
    assert cmd(gcs, m.MAV_CMD_DO_SET_MODE, 1, 4, 3) == m.MAV_RESULT_ACCEPTED  # HOLD
    assert mock.control(cmd="state")["mode"] == "HOLD"
    assert cmd(gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 0) == m.MAV_RESULT_DENIED  # not in the air
    assert cmd(gcs, m.MAV_CMD_COMPONENT_ARM_DISARM, 1) == m.MAV_RESULT_ACCEPTED
    mock.control(cmd="refuse_offboard", on=True)
    stream(gcs, 1.3)
    assert offboard(gcs) == m.MAV_RESULT_DENIED
    mock.control(cmd="pilot_mode", mode="ALTCTL")
    hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
    assert hb.custom_mode == 2 << 16
    mock.control(cmd="heartbeat", on=False)
    gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)  # one may be in flight
    assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.5) is None
    assert gcs.recv_match(type="ATTITUDE", blocking=True, timeout=1) is not None  # telemetry goes on
    bad = mock._sock
    bad.sendto(b"not json", ("127.0.0.1", mock.control_port))
    import json

    data, _ = bad.recvfrom(65536)
    assert json.loads(data)["ok"] is False
    st = mock.control(cmd="state")
    assert st["armed"] and not st["heartbeat"] and st["position_ned_m"][2] < -1.0


def test_land_and_return_to_launch_commands(peer):
    """MAVSDK's action land / return_to_launch (the target-loss policy's LAND / RTL): the mock
    switches mode as PX4 does; RTL flies back above the start point, then lands."""
    gcs, mock, _ = peer
    assert cmd(gcs, m.MAV_CMD_NAV_RETURN_TO_LAUNCH) == m.MAV_RESULT_ACCEPTED
    assert mock.control(cmd="state")["mode"] in ("RTL", "LAND")  # the start point is home: lands at once
    assert cmd(gcs, m.MAV_CMD_NAV_LAND, 0, 0, 0, float("nan")) == m.MAV_RESULT_ACCEPTED
    assert mock.control(cmd="state")["mode"] == "LAND"
    hb = None
    for _ in range(20):
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if hb is not None and hb.custom_mode == (4 << 16 | 6 << 24):
            break
    assert hb is not None and hb.custom_mode == (4 << 16 | 6 << 24)  # AUTO.LAND reported
    reqs = [r for r in mock.records() if r["kind"] == "command" and r["command"] in (20, 21)]
    assert [r["mode_requested"] for r in reqs] == ["RTL", "LAND"]
