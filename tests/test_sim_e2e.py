"""End to end: `companion sim --perception oracle` flies the real app against the simulator peer
(mock PX4 over MAVSDK/UDP, rotorpy physics, synthetic camera) and the report says it followed."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("rotorpy")
pytest.importorskip("pymavlink")


def _sim(tmp_path, scenario, duration, *extra):
    out = tmp_path / scenario
    cmd = [sys.executable, "-m", "companion", "sim", "--scenario", scenario, "--perception", "oracle",
           "--duration", str(duration), "--seed", "1", "--no-video", "--width", "480", "--height", "272",
           "--out", str(out), *extra]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert f"report: {out}/report.json" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert (out / "flight.png").stat().st_size > 10_000
    # the app's transitions, so that a failed assertion says why (watchdog, stale telemetry, lost, ...)
    rep["_transitions"] = [json.loads(x)["v"][1:] for x in (out / "app.jsonl").read_text().splitlines()
                           if '"kind": "state"' in x]
    return rep


def _common(rep):
    assert rep["engaged"], rep
    assert rep["target_in_view_fraction"] >= 0.95, ("target in view", rep)
    assert rep["offboard_time_fraction"] >= 0.90, ("offboard", rep["offboard_time_fraction"], rep["_transitions"])
    assert not rep["collided"] and not rep["crashed"], ("collision", rep)
    assert rep["setpoint_rate_hz_median"] > 50, ("setpoint rate", rep)
    assert rep["frames_processed"] > 0.5 * rep["frames_rendered_in_flight"], ("frames", rep)
    assert rep["tracked_fraction"] >= 0.7, ("tracked", rep)
    for k in ("scenario", "profile", "seed", "duration_s", "setpoint_gap_ms_max", "mean_iou", "image_error_px_median",
              "distance_m_initial", "distance_m_final", "distance_m_min", "speed_mps_max", "end_state",
              "frames_rendered", "frames_dropped", "git_commit"):
        assert k in rep


@pytest.mark.slow
def test_corridor_indoor_oracle(tmp_path):
    rep = _sim(tmp_path, "corridor", 8)
    _common(rep)
    assert rep["profile"] == "indoor"
    assert rep["distance_m_final"] < rep["distance_m_initial"] - 2.0  # it approached the bin


@pytest.mark.slow
def test_park_run_outdoor_oracle(tmp_path):
    rep = _sim(tmp_path, "park-run", 9)
    _common(rep)
    assert rep["profile"] == "outdoor"
    assert rep["speed_mps_max"] > 4.0  # it ran after the runner
    assert rep["distance_m_final"] < 20.0
