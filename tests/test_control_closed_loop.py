"""Closed loop on the lockstep simulator (the one vehicle model: rotorpy under the PX4 emulation):
the real Tracker and VisualController on simulated time, the oracle box as their input (control
alone), small frames with the gains scaled to them."""

import json
import math

import pytest

pytest.importorskip("rotorpy")

from companion.sim.drivers.fly import fly  # noqa: E402

SMALL = {"width": 480, "height": 272, "video": False, "perception": "oracle", "echo": lambda *a: None}


def _standoff_distances(out):
    """Horizontal distance drone -> the target's axis in OFFBOARD (50 Hz truth)."""
    rows = [json.loads(x) for x in (out / "truth.jsonl").read_text().splitlines()]
    return [math.hypot(r["pos"][0] - r["target_pos"][0], r["pos"][1] - r["target_pos"][1])
            for r in rows if r["kind"] == "truth" and r["mode"] == "OFFBOARD"]


@pytest.mark.slow
def test_corridor_standoff_reaches_and_holds(tmp_path):
    """Indoor profile, stand-off mode: the bin's box grows to ``target_height_frac`` of the image
    and the drone holds there, short of it, without touching a wall or the bin."""
    rep = fly(None, "corridor", 2, duration_s=22.0, out_dir=tmp_path, **SMALL)
    assert rep["engaged"] and not rep["collided"] and not rep["crashed"]
    assert rep["target_in_view_fraction"] == 1.0 and rep["tracked_fraction"] > 0.99
    d = _standoff_distances(tmp_path)
    last = d[-150:]  # the last 3 s
    assert d[0] - last[-1] > 5.0  # it approached
    assert max(last) - min(last) < 0.15 and 1.5 < last[-1] < 4.0  # and holds there
    assert min(d) > 1.0  # no overshoot into the bin


def test_paper_mode_never_stops_approaching(tmp_path):
    """The motivation for the stand-off: the paper's constant push flies into the object."""
    rep = fly(None, "corridor", 1, duration_s=14.0, out_dir=tmp_path, overrides={"controller.mode": "paper", "controller.standoff": {}}, **SMALL)
    assert rep["collided"] or min(_standoff_distances(tmp_path)) < 0.8


@pytest.mark.parametrize("seed", [0, 3])
def test_park_run_keeps_the_runner_in_view(tmp_path, seed):
    """Outdoor profile: a person running a curved path, accelerating to 7 m/s."""
    rep = fly(None, "park-run", seed, duration_s=12.0, out_dir=tmp_path, **SMALL)
    assert rep["target_in_view_fraction"] >= 0.95 and rep["tracked_fraction"] >= 0.95
    assert not rep["crashed"] and not rep["collided"]
    assert rep["speed_mps_max"] > 4.0 and rep["distance_m_final"] < 15.0
