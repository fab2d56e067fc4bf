"""The lockstep simulator: the same flight every time, the control loop on simulated time, the
modelled perception latency and the one-worker queue, and `companion sim` flying it by default.
Flights are short and small-framed (CI)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("rotorpy")

from companion.sim.drivers.fly import fly  # noqa: E402
from companion.sim.report import WALL_FIELDS, comparable  # noqa: E402

SMALL = {"width": 160, "height": 96}
QUIET = {"echo": lambda *a: None}


def test_the_same_flight_twice_gives_the_same_report_and_frames(tmp_path):
    """The real embedded detector and tracker on rendered pixels: every field but the wall-clock
    ones, and a hash of every frame, are equal (a 10 Hz camera to keep CI short)."""
    kw = dict(perception="pipeline", video=False, duration_s=1.0, render="all",
              overrides={"camera.rate_hz": 10.0}, **SMALL, **QUIET)
    a = fly(None, "distractors", 2, out_dir=tmp_path / "a", **kw)
    b = fly(None, "distractors", 2, out_dir=tmp_path / "b", **kw)
    assert a["engaged"] and a["frames_processed"] > 15
    assert a["frames_sha256"] and a["frames_sha256"] == b["frames_sha256"]
    assert comparable(a) == comparable(b), {k: (a[k], b[k]) for k in comparable(a) if a[k] != b[k]}
    assert set(WALL_FIELDS) <= set(a)
    kw["perception"] = "oracle"  # another seed is another flight (the oracle's pixels are as rendered)
    c = fly(None, "distractors", 3, out_dir=tmp_path / "c", **kw)
    assert c["frames_sha256"] and c["frames_sha256"] != a["frames_sha256"]


def test_oracle_park_run_follows_at_the_cameras_rate(tmp_path):
    rep = fly(None, "park-run", 0, perception="oracle", video=False, duration_s=6.0, out_dir=tmp_path, **SMALL, **QUIET)
    assert rep["clock"] == "lockstep" and rep["engaged"]
    assert rep["target_in_view_fraction"] == 1.0 and not rep["collided"] and not rep["crashed"]
    assert rep["offboard_time_fraction"] == 1.0 and rep["tracked_fraction"] >= 0.95
    assert rep["speed_mps_max"] > 3.0  # it ran after the runner
    assert rep["perception_rate_hz"] == pytest.approx(60.0, abs=0.5)  # every frame of camera.rate_hz
    assert rep["perception_latency_s"] == pytest.approx(1 / 60, abs=1e-4)  # one camera period
    assert rep["setpoint_rate_hz_median"] == pytest.approx(100.0, abs=0.01)  # the tick on the same clock
    assert rep["setpoint_gap_ms_max"] == pytest.approx(10.0, abs=0.01)
    assert rep["frames_sha256"] is None and rep["render_pixels"] is False  # the oracle needs no pixels
    assert rep["real_time_factor"] > 0 and rep["frames_dropped"] == 0
    assert rep["end_state"] == {"app": "DONE: simulated flight complete", "px4_mode": "HOLD"}


def test_modelled_latency_and_one_busy_worker(tmp_path):
    """2.5 camera periods of latency: the one worker is busy 2.5 periods per frame (24 Hz), takes the
    newest waiting frame when it frees up (the others are dropped, counted), and detections arrive
    2.5 periods after the worker took their frame (2.5-3 after its capture)."""
    p = 1 / 60
    rep = fly(None, "park-run", 1, perception="oracle", video=False, duration_s=3.0, out_dir=tmp_path,
              overrides={"sim.perception_latency_s": 2.5 * p}, **SMALL, **QUIET)
    assert rep["engaged"] and not rep["collided"]
    assert 2.5 * p <= rep["perception_latency_s"] <= 3.0 * p
    assert rep["perception_rate_hz"] == pytest.approx(24.0, abs=1.0)
    assert rep["frames_dropped"] > 0.45 * rep["frames_rendered"]


def test_measured_latency_scales_with_the_compute_speedup(tmp_path):
    slow = fly(None, "park-run", 1, perception="oracle", video=False, duration_s=1.0, out_dir=tmp_path / "a",
               latency="measured", **SMALL, **QUIET)
    fast = fly(None, "park-run", 1, perception="oracle", video=False, duration_s=1.0, out_dir=tmp_path / "b",
               latency="measured", overrides={"sim.compute_speedup": 50.0}, **SMALL, **QUIET)
    assert slow["perception_latency_model"] == "measured" and fast["compute_speedup"] == 50.0
    assert slow["perception_latency_s"] > 0 and fast["perception_latency_s"] > 0
    assert fast["perception_latency_s"] < slow["perception_latency_s"] / 5  # ~1/50, host noise aside


def test_companion_sim_flies_lockstep_by_default(tmp_path):
    out = tmp_path / "cli"
    r = subprocess.run([sys.executable, "-m", "companion", "sim", "--scenario", "park-run", "--perception", "oracle",
                        "--duration", "1.5", "--no-video", "--width", "160", "--height", "96", "--out", str(out),
                        "--set", "controller.tilt_max_deg=30"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "LOCKSTEP" in r.stdout and "clock: lockstep" in r.stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["clock"] == "lockstep" and rep["engaged"]
    assert "tilt_max_deg = 30.0" in (out / "profile.toml").read_text()
    bad = subprocess.run([sys.executable, "-m", "companion", "sim", "--clock", "realtime", "--latency", "measured"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "lockstep's" in bad.stdout


@pytest.mark.slow
def test_target_loss_lands_through_px4_when_the_profile_says_so(tmp_path):
    """occlusion, seed 1, the true box: the runner passes behind the hedge and the app loses it
    (COASTING -> LOST); with target_lost_sequence = ["hold", "land"] PX4 lands the vehicle (LAND,
    then disarmed on the ground) instead of holding it in the air."""
    rep = fly(None, "occlusion", 1, perception="oracle", video=False, duration_s=12.0, out_dir=tmp_path,
              overrides={"safety.target_lost_sequence": ["hold", "land"]}, **SMALL, **QUIET)
    px4 = [json.loads(x) for x in (tmp_path / "px4.jsonl").read_text().splitlines()]
    modes = [r["to"] for r in px4 if r.get("kind") == "mode"]
    assert modes[:2] == ["OFFBOARD", "LAND"], modes
    truth = [json.loads(x) for x in (tmp_path / "truth.jsonl").read_text().splitlines()]
    last = [r for r in truth if r["kind"] == "truth"][-1]
    assert last["on_ground"] and not rep["crashed"] and rep["end_state"]["px4_mode"] == "HOLD"  # landed, disarmed
