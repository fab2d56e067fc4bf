"""One function to fly the simulator: ``fly(profile, scenario, seed, clock=..., ...) -> report``.

``clock="lockstep"`` (default): :mod:`companion.sim.drivers.lockstep` -- everything in this process
on simulated time, perception on every camera frame with a modelled (or measured) latency, the
same report for the same inputs.  ``clock="realtime"``: :mod:`companion.sim.drivers.realtime` --
the real app over MAVSDK and UDP against the peer process, on the host's clock (the integration
flight).  Both write DIR/report.json (:mod:`companion.sim.report`), flight.png, app.jsonl,
px4.jsonl, truth.jsonl, profile.toml and (with ``video``) track.mp4, and return the report.
"""

from __future__ import annotations

CLOCKS = ("lockstep", "realtime")


def fly(profile: str | None = None, scenario: str = "park-run", seed: int = 0, *, clock: str = "lockstep",
        perception: str = "pipeline", out_dir="sim_out", duration_s: float = 20.0, video: bool = True,
        width: int | None = None, height: int | None = None, latency: str = "model", record_dir: str | None = None,
        overrides: dict | None = None, liveview: bool = False, render: str | None = None, echo=print) -> dict:
    """Fly ``scenario`` with ``profile`` (default: the scenario's own) and return its report.

    ``overrides``: dotted profile fields (``{"controller.kp_phi": 0.004}``) applied before the
    simulator's own.  ``latency`` (lockstep): ``"model"`` (``sim.perception_latency_s``) or
    ``"measured"`` (this host's time per frame / ``sim.compute_speedup``).  ``liveview`` and
    ``render`` (``demand`` | ``all``) are the real-time path's; lockstep takes ``render="all"`` to
    draw pixels even when nothing reads them."""
    from companion.sim.world.scenarios import default_profile

    profile = profile or default_profile(scenario)
    if clock == "lockstep":
        from companion.sim.drivers.lockstep import fly_lockstep

        return fly_lockstep(profile, scenario, duration_s=duration_s, seed=seed, out_dir=out_dir,
                            perception=perception, video=video, width=width, height=height, latency=latency,
                            record_dir=record_dir, overrides=overrides, render=render or "auto", echo=echo)
    if clock == "realtime":
        from companion.sim.drivers.realtime import run_sim

        if latency != "model":
            raise ValueError("--latency measured is lockstep's (real time measures itself)")
        return run_sim(profile, scenario, duration_s=duration_s, seed=seed, out_dir=out_dir, perception=perception,
                       video=video, width=width, height=height, render=render or "demand", record_dir=record_dir,
                       liveview=liveview, overrides=overrides, echo=echo)
    raise ValueError(f"clock must be one of {CLOCKS}, not {clock!r}")
