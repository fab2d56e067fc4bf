"""Issue 10, item 5: the hover thrust comes from PX4 (MPC_THR_HOVER through MAVSDK's param plugin)
unless the profile pins ``controller.hover_thrust_01``.  The mock PX4 serves the parameter protocol
as PX4 does (checked with pymavlink), the real app reads it over MAVSDK (both ways, and the failure),
and the lockstep driver takes it from the same emulation's parameters."""

from __future__ import annotations

import asyncio
import logging
import os
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

from companion.app import App  # noqa: E402
from companion.app import core as C  # noqa: E402
from companion.clock import SimClock  # noqa: E402
from companion.config import load_profile  # noqa: E402
from companion.control.hover import HoverHold, resolve_hover_thrust  # noqa: E402
from companion.io.prompt import PointPrompt  # noqa: E402
from companion.sim.px4.direct import DirectLink  # noqa: E402
from companion.sim.px4.emulator import Px4Emulator  # noqa: E402
from companion.sim.px4.params import ParamTable  # noqa: E402
from companion.sim.vehicle.point_mass import PointMassVehicle  # noqa: E402
from px4mock import MockPx4Process, free_udp_port  # noqa: E402

m = mavutil.mavlink
IND = load_profile("indoor")


def pinned(v):
    return IND.controller.model_copy(update={"hover_thrust_01": v})


# ------------------------------------------------------------------ the decision (pure)
def test_the_shipped_profiles_read_it_from_px4():
    assert IND.controller.hover_thrust_01 is None and load_profile("outdoor").controller.hover_thrust_01 is None


def test_resolve_hover_thrust_every_way():
    c = resolve_hover_thrust(IND.controller, 0.62)
    assert (c.value_01, c.origin, c.warning, c.error) == (0.62, "px4", "", "")
    c = resolve_hover_thrust(pinned(0.6), 0.62)  # within 0.05: the pin, quietly
    assert (c.value_01, c.origin, c.warning) == (0.6, "profile", "")
    c = resolve_hover_thrust(pinned(0.5), 0.62)
    assert c.value_01 == 0.5 and "PX4's MPC_THR_HOVER is 0.620" in c.warning
    c = resolve_hover_thrust(pinned(0.5), None, "TIMEOUT")
    assert c.value_01 == 0.5 and "could not be read (TIMEOUT)" in c.warning
    c = resolve_hover_thrust(IND.controller, None, "TIMEOUT")
    assert c.value_01 is None and "pin controller.hover_thrust_01" in c.error
    c = resolve_hover_thrust(IND.controller, 0.95)  # above the profile's thrust_max_01: nonsense
    assert c.value_01 is None and "outside" in c.error


def test_the_core_flies_what_link_ready_carries_and_never_a_guess():
    core = C.FlightCore(IND, HoverHold(IND.controller))
    core.event(0.0, C.LinkReady(hover_thrust_01=0.62))
    assert core.state.value == "WAITING_FOR_TARGET" and core.hover_thrust_01 == 0.62
    assert core.command_source.hover_thrust_01 == 0.62 and core._pre_stream.hover_thrust_01 == 0.62
    core = C.FlightCore(IND, HoverHold(IND.controller))
    s = core.event(0.0, C.LinkReady())  # nothing read, nothing pinned
    assert core.state.value == "DONE" and any(isinstance(a, C.Finish) for a in s.actions)
    with pytest.raises(RuntimeError):
        HoverHold(IND.controller).step(None, None, 0.0)  # a source without a hover thrust never flies


def test_lockstep_link_reads_the_emulations_parameter():
    e = Px4Emulator(PointMassVehicle(hover_thrust_01=0.55), params=ParamTable({"MPC_THR_HOVER": 0.55}))
    link = DirectLink(e, IND.link, SimClock())
    assert link.read_param_float("MPC_THR_HOVER") == (0.55, "")
    assert resolve_hover_thrust(IND.controller, *link.read_param_float("MPC_THR_HOVER")).value_01 == 0.55
    assert link.read_param_float("NOPE")[0] is None


# ------------------------------------------------------------------ the mock's parameter protocol
@pytest.fixture
def gcs_and_mock(tmp_path):
    port = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=195, dialect="common")
    mock = MockPx4Process(port, tmp_path / "log.jsonl")
    assert gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
    yield gcs, mock
    mock.stop()
    gcs.close()


def _values(gcs, n, timeout_s=3.0):
    out, t_end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < t_end:
        msg = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if msg is not None:
            out.append(msg)
    return out


@pytest.mark.timeout(60)
def test_mock_serves_param_read_list_and_set_as_px4(gcs_and_mock):
    gcs, mock = gcs_and_mock
    names = ParamTable().names()
    gcs.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    (v,) = _values(gcs, 1)
    assert (v.param_id, v.param_type, v.param_count, v.param_index) == \
        ("MPC_THR_HOVER", m.MAV_PARAM_TYPE_REAL32, len(names), names.index("MPC_THR_HOVER"))
    assert v.param_value == pytest.approx(0.5)
    gcs.mav.param_request_read_send(1, 1, b"", names.index("COM_OBL_RC_ACT"))  # by index; INT32 byte-wise
    (v,) = _values(gcs, 1)
    assert v.param_id == "COM_OBL_RC_ACT" and v.param_type == m.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", v.param_value))[0] == 5
    gcs.mav.param_request_list_send(1, 1)
    got = _values(gcs, len(names))
    assert [x.param_id for x in got] == names and [x.param_index for x in got] == list(range(len(names)))
    gcs.mav.param_set_send(1, 1, b"MPC_THR_HOVER", 0.62, m.MAV_PARAM_TYPE_REAL32)
    (v,) = _values(gcs, 1)
    assert v.param_id == "MPC_THR_HOVER" and v.param_value == pytest.approx(0.62)
    assert mock.control(cmd="state")["ok"]
    gcs.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)  # PX4 stays silent
    assert _values(gcs, 1, timeout_s=0.5) == []
    mock.control(cmd="params", on=False)
    gcs.mav.param_request_read_send(1, 1, b"MPC_THR_HOVER", -1)
    assert _values(gcs, 1, timeout_s=0.5) == []


# ------------------------------------------------------------------ the real app over MAVSDK
async def _fly_until_streaming(tmp_path, px4_hover, **overrides):
    """App (MAVSDK) + mock PX4 with MPC_THR_HOVER = px4_hover; -> (rc or None, app, mock setpoint thrusts)."""
    port = free_udp_port()
    prof = load_profile("indoor").with_overrides({"link.connect_url": f"udpin://127.0.0.1:{port}",
                                                  "link.telemetry_stale_s": 0.6, "safety.command_max_age_s": 0.5,
                                                  **overrides})
    app = App(prof, command_source=HoverHold(prof.controller), handle_signals=False)
    run = asyncio.ensure_future(app.run())
    mock = MockPx4Process(port, tmp_path / "mock.jsonl")
    try:
        if px4_hover is None:
            mock.control(cmd="params", on=False)
        else:
            mock.control(cmd="param", name="MPC_THR_HOVER", value=px4_hover)
        app.inbox.put(PointPrompt(1.0, 1.0))
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and not run.done() and len(mock.setpoints()) < 20:
            await asyncio.sleep(0.05)
        if not run.done():
            app.request_stop("test over")
        rc = await asyncio.wait_for(run, 15.0)
        return rc, app, [r["thrust"] for r in mock.setpoints()]
    finally:
        mock.stop()


@pytest.mark.timeout(120)
async def test_app_flies_px4s_mpc_thr_hover(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="companion.app")
    rc, app, thrusts = await _fly_until_streaming(tmp_path, 0.62)
    assert rc == 0 and len(thrusts) >= 20
    assert app.core.hover_thrust_01 == pytest.approx(0.62, abs=1e-6)
    assert all(t == pytest.approx(0.62, abs=1e-6) for t in thrusts)  # the pre-OFFBOARD stream is at hover
    assert "hover thrust 0.620 (PX4's MPC_THR_HOVER)" in caplog.text


@pytest.mark.timeout(120)
async def test_a_pinned_hover_thrust_wins_and_a_difference_warns(tmp_path, caplog):
    rc, app, thrusts = await _fly_until_streaming(tmp_path, 0.62, **{"controller.hover_thrust_01": 0.5})
    assert rc == 0 and len(thrusts) >= 20 and all(t == pytest.approx(0.5) for t in thrusts)
    assert "pinned by the profile, but PX4's MPC_THR_HOVER is 0.620" in caplog.text


@pytest.mark.timeout(120)
async def test_unreadable_and_unpinned_refuses_to_start(tmp_path, caplog):
    rc, app, thrusts = await _fly_until_streaming(tmp_path, None)
    assert rc == 2 and thrusts == [] and app.state.value == "DONE"
    assert "cannot read MPC_THR_HOVER from PX4" in caplog.text
