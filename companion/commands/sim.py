"""`companion sim`: fly the real app against a simulated PX4 quadrotor with a synthetic camera."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from companion.sim.scenarios import SCENARIOS

    p = sub.add_parser("sim", help="closed-loop flight against the simulator (mock PX4 + rotorpy + synthetic camera)",
                       description="Starts the simulator peer, runs the app against it through MAVSDK, prompts the "
                                   "target at its true box centre, and writes report.json, flight.png and track.mp4.")
    p.add_argument("--profile", default=None, help="indoor | outdoor | FILE (default: the scenario's own)")
    p.add_argument("--scenario", default="park-run", choices=SCENARIOS)
    p.add_argument("--duration", type=float, default=20.0, help="seconds of flight after OFFBOARD engages (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default runs/sim-SCENARIO)")
    p.add_argument("--perception", choices=("pipeline", "oracle"), default="pipeline",
                   help="pipeline: the real detector + tracker; oracle: the true box + the profile's noise")
    p.add_argument("--no-video", action="store_true", help="skip track.mp4")
    p.add_argument("--render", choices=("demand", "all"), default="demand",
                   help="demand (default): skip camera ticks while the app has not taken the last frame "
                        "(saves the CPU its perception needs); all: render every tick of sim.camera_rate_hz")
    p.add_argument("--record", default=None, metavar="DIR", help="record the flight for `companion replay` (as `companion run --record`)")
    p.add_argument("--no-liveview", action="store_true", help="no live view / JSON API server during the flight")
    p.add_argument("--width", type=int, default=None, help="frame width (intrinsics scaled; default the profile's)")
    p.add_argument("--height", type=int, default=None, help="frame height")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from companion.config import ProfileError
    from companion.operator.recorder import RecorderError
    from companion.sim.runner import run_sim
    from companion.sim.scenarios import default_profile

    if (args.width is None) != (args.height is None):
        print("companion sim: give both --width and --height")
        return 2
    if args.duration <= 0:
        print("companion sim: --duration must be > 0")
        return 2
    import os

    try:  # the app and the simulated autopilot (the peer does the same) outrank the renderer
        os.setpriority(os.PRIO_PROCESS, 0, -10)
    except OSError:
        pass  # not permitted: default priority
    profile = args.profile or default_profile(args.scenario)
    out = args.out or f"runs/sim-{args.scenario}"
    try:
        rep = run_sim(profile, args.scenario, duration_s=args.duration, seed=args.seed, out_dir=out,
                      perception=args.perception, video=not args.no_video, width=args.width, height=args.height,
                      render=args.render, record_dir=args.record, liveview=not args.no_liveview)
    except ProfileError as e:
        print("\n".join(e.lines()))
        return 2
    except RecorderError as e:
        print(f"companion sim: recording: {e}")
        return 2
    keys = ("offboard_time_fraction", "target_in_view_fraction", "tracked_fraction", "mean_iou",
            "image_error_px_median", "distance_m_initial", "distance_m_final", "distance_m_min", "speed_mps_max",
            "collided", "collisions", "end_state", "frames_rendered", "frames_processed", "frames_dropped", "wall_time_s")
    for k in keys:
        print(f"  {k}: {rep.get(k)}")
    print(f"report: {out}/report.json")
    print(f"plot:   {out}/flight.png")
    if not args.no_video:
        print(f"video:  {out}/track.mp4")
    return 0 if rep.get("engaged") else 1
