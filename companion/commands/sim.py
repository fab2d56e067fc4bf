"""`companion sim`: fly the app against a simulated PX4 quadrotor with a synthetic camera.

``--clock lockstep`` (default): one process on simulated time (:mod:`companion.sim.drivers.lockstep`);
``--clock realtime``: the real app over MAVSDK/UDP against the peer process (today's integration
flight, :mod:`companion.sim.drivers.realtime`).  The function behind it: :func:`companion.sim.drivers.fly.fly`.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from companion.sim.world.scenarios import SCENARIOS

    p = sub.add_parser("sim", help="closed-loop flight against the simulator (PX4 emulation + rotorpy + synthetic camera)",
                       description="Flies the app against the simulated PX4 quadrotor, prompts the target at its true "
                                   "box centre, and writes report.json, flight.png and track.mp4.  Lockstep (default): "
                                   "everything in one process on simulated time, perception on every camera frame, "
                                   "the same flight every time.  Real time: the app over MAVSDK/UDP against the peer "
                                   "process, on this host's clock.")
    p.add_argument("--profile", default=None, help="indoor | outdoor | FILE (default: the scenario's own)")
    p.add_argument("--scenario", default="park-run", choices=SCENARIOS)
    p.add_argument("--duration", type=float, default=20.0, help="seconds of flight after OFFBOARD engages (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default runs/sim-SCENARIO)")
    p.add_argument("--perception", choices=("pipeline", "oracle"), default="pipeline",
                   help="pipeline: the real detector + tracker; oracle: the true box + the profile's noise")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep (default): simulated time, camera.rate_hz frames, modelled perception latency; "
                        "realtime: the app over MAVSDK/UDP against the peer process")
    p.add_argument("--latency", choices=("model", "measured"), default="model",
                   help="lockstep: model = sim.perception_latency_s (default one camera period); measured = this "
                        "host's time per frame / sim.compute_speedup")
    p.add_argument("--set", action="append", default=[], metavar="dotted.field=VALUE",
                   help="override a profile field for this flight (repeatable), e.g. controller.kp_phi=0.004")
    p.add_argument("--no-video", action="store_true", help="skip track.mp4")
    p.add_argument("--render", choices=("demand", "all"), default=None,
                   help="realtime: demand (default) skips camera ticks while the app has not taken the last frame "
                        "(saves the CPU its perception needs), all renders every tick of sim.camera_rate_hz; "
                        "lockstep: all draws pixels even when nothing reads them (oracle without video)")
    p.add_argument("--record", default=None, metavar="DIR", help="record the flight for `companion replay` (as `companion run --record`)")
    p.add_argument("--no-liveview", action="store_true", help="realtime: no live view / JSON API server during the flight")
    p.add_argument("--width", type=int, default=None, help="frame width (intrinsics scaled; default the profile's)")
    p.add_argument("--height", type=int, default=None, help="frame height")
    p.set_defaults(func=run)


def parse_sets(items: list[str]) -> dict:
    """``--set a.b=V``: V as JSON when it parses (numbers, true/false, quoted strings), else a string."""
    import json

    out = {}
    for it in items:
        key, sep, val = it.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {it!r}: expected dotted.field=VALUE")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = val
    return out


def run(args: argparse.Namespace) -> int:
    from companion.config import ProfileError
    from companion.operator.recorder import RecorderError
    from companion.sim.drivers.fly import fly
    from companion.sim.world.scenarios import default_profile

    if (args.width is None) != (args.height is None):
        print("companion sim: give both --width and --height")
        return 2
    if args.duration <= 0:
        print("companion sim: --duration must be > 0")
        return 2
    if args.clock == "realtime" and args.latency != "model":
        print("companion sim: --latency measured is lockstep's (a real-time flight measures itself)")
        return 2
    try:
        overrides = parse_sets(args.set)
    except ValueError as e:
        print(f"companion sim: {e}")
        return 2
    import os

    if args.clock == "realtime":
        try:  # the app and the simulated autopilot (the peer does the same) outrank the renderer
            os.setpriority(os.PRIO_PROCESS, 0, -10)
        except OSError:
            pass  # not permitted: default priority
    profile = args.profile or default_profile(args.scenario)
    out = args.out or f"runs/sim-{args.scenario}"
    try:
        rep = fly(profile, args.scenario, args.seed, clock=args.clock, perception=args.perception, out_dir=out,
                  duration_s=args.duration, video=not args.no_video, width=args.width, height=args.height,
                  latency=args.latency, record_dir=args.record, overrides=overrides or None,
                  liveview=not args.no_liveview, render=args.render)
    except ProfileError as e:
        print("\n".join(e.lines()))
        return 2
    except RecorderError as e:
        print(f"companion sim: recording: {e}")
        return 2
    keys = ("clock", "offboard_time_fraction", "target_in_view_fraction", "tracked_fraction", "mean_iou",
            "image_error_px_median", "distance_m_initial", "distance_m_final", "distance_m_min", "speed_mps_max",
            "collided", "collisions", "end_state", "perception_rate_hz", "perception_latency_s", "frames_rendered",
            "frames_processed", "frames_dropped", "real_time_factor", "wall_time_s")
    for k in keys:
        print(f"  {k}: {rep.get(k)}")
    print(f"report: {out}/report.json")
    print(f"plot:   {out}/flight.png")
    if not args.no_video:
        print(f"video:  {out}/track.mp4")
    return 0 if rep.get("engaged") else 1
