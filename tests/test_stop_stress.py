"""Issue 10, item 1: every stop is clean.  SIGTERM / SIGINT at random instants in every flight state
(start-up, connecting, waiting, streaming, OFFBOARD, a dead link and its hand-back, the pilot taking
over, done; and with torch busy in the perception worker) against the mock PX4 process: every exit
status 0, never ``terminate called`` (the SIGABRT of interpreter finalization under a thread in C++),
the app gone within 2 s of receiving the signal by its own clock, and PX4 asked for HOLD whenever
the app was flying OFFBOARD on a live link.  Runs four apps side by side (tests/stop_stress.py)."""

from __future__ import annotations

import pytest

from stop_stress import ENGAGED, run_stress, summary

RUNS, SLOTS, PERCEPTION_RUNS = 56, 4, 4  # "done" runs may end by themselves before their signal


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_sigterm_and_sigint_at_random_instants_always_exit_0_within_2s(tmp_path):
    results = run_stress(tmp_path, RUNS, SLOTS, PERCEPTION_RUNS, seed=10)
    print("\n" + summary(results))
    signalled = [r for r in results if r.signalled]
    assert len(signalled) >= 50
    for r in results:
        where = f"{r.scenario} run in {r.state} ({r.sig}): rc {r.rc}, notes {r.notes}\n{r.stderr[-3000:]}"
        assert r.rc == 0, where
        assert "terminate called" not in r.stderr and "Traceback" not in r.stderr, where
        assert "still running after the stop budget" not in r.stderr or r.scenario == "perception", where
        if not r.signalled:
            continue
        # The 2 s are the app's: from its handler to its last line before the process ends (its own
        # clock).  What this test sees on top (the kernel reaping, this process's own scheduling at
        # a load of 10+ on two cores) is reported, not asserted.
        assert r.app_exit_s is not None, where
        assert r.app_exit_s <= 2.0, f"exit {r.app_exit_s:.2f} s after the signal: {where}"
        if r.state_at_stop in ENGAGED and r.link_alive:  # flying OFFBOARD when its stop began
            assert r.hold_after_signal, f"no HOLD requested: {where}"
    states = {r.state for r in signalled}
    for want in ("starting", "connecting", "WAITING_FOR_TARGET", "ARMED_STREAMING", "OFFBOARD_TRACKING"):
        assert want in states, f"no signal landed in {want}: {sorted(states)}"
    assert any(not r.link_alive for r in signalled if r.state != "connecting"), "no signal on a dead link"
    # and with torch at work in the perception worker (where the aborts came from)
    assert any(r.scenario == "perception" and r.state in ENGAGED for r in signalled), \
        [(r.state, r.notes) for r in results if r.scenario == "perception"]
