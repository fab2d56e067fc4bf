"""Closed loop, faster than real time (tools/tune_controller.py): the real Tracker and
VisualController on a PX4-like point-mass quadrotor with a pinhole camera."""

import importlib.util
import math
import sys
from pathlib import Path

import pytest

_spec = importlib.util.spec_from_file_location(
    "tune_controller", Path(__file__).resolve().parents[1] / "tools" / "tune_controller.py")
tc = importlib.util.module_from_spec(_spec)
sys.modules["tune_controller"] = tc  # dataclasses look their module up
_spec.loader.exec_module(tc)


def test_corridor_standoff_reaches_and_holds():
    """Indoor profile, stand-off mode: a 1 m object 10 m ahead.  The stand-off is where the box is
    35 % of the image height: 520 px * 1 m / (0.35 * 544 px) = 2.73 m from its front face."""
    r = tc.run("corridor", duration_s=25.0, seed=1)
    assert r["mode"] == "standoff"
    assert not r["collision"] and not r["crashed"]
    assert r["in_view_frac"] == 1.0 and r["tracked_frac"] > 0.99
    assert abs(r["final_dist_m"] - 520.0 / (0.35 * 544)) < 0.15
    assert r["last5s_std_dist_m"] < 0.1
    assert r["min_dist_m"] > 2.3  # no overshoot into the object
    assert r["max_speed_mps"] < 1.5 * 1.1  # the profile's speed bound (1.5 m/s, assumed 1 m height)


def test_corridor_standoff_in_the_simulators_corridor():
    """The simulator's corridor (an irregular 1.1 m bin ~13 m ahead, walls): no wall or bin hit."""
    r = tc.run("corridor", duration_s=30.0, seed=2, world="sim")
    assert not r["collision"] and not r["crashed"] and r["tracked_frac"] > 0.99
    assert r["last5s_std_dist_m"] < 0.1 and 2.0 < r["final_dist_m"] < 3.5


def test_paper_mode_never_stops_approaching():
    """The motivation for the stand-off: the paper's constant push flies into the object."""
    r = tc.run("corridor", mode="paper", duration_s=20.0, seed=1)
    assert r["min_dist_m"] < 0.5 or r["collision"]


@pytest.mark.parametrize("seed,world,duration", [(0, "own", 30.0), (3, "own", 30.0), (1, "sim", 20.0)])
def test_park_run_keeps_the_runner_in_view(seed, world, duration):
    """Outdoor profile: a person running a curved path at up to 7 m/s (the harness's own path, and
    the simulator's park-run geometry and path; its runner reaches the treeline after ~25 s)."""
    r = tc.run("park-run", duration_s=duration, seed=seed, world=world)
    assert r["in_view_frac"] >= 0.95 and r["tracked_frac"] >= 0.95
    assert not r["crashed"] and not r["collision"]
    assert math.isfinite(r["final_dist_m"]) and r["last5s_mean_dist_m"] < 15.0
