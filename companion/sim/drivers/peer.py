"""The real-time simulator peer process: the PX4 emulation over MAVLink + the rotorpy vehicle + a
scenario + the synthetic camera + the frame server + a ground-truth log.

Run (``companion sim --clock realtime`` does this for you)::

    python -m companion.sim.drivers.peer --scenario park-run --seed 0 --profile P.toml \\
        --mavlink udpout:127.0.0.1:14540 --frame-port 5600 --truth-log truth.jsonl --log px4.jsonl

Every other flag goes to :mod:`companion.sim.px4.cli` unchanged.  The camera is a mock extension
(:func:`attach`): the physics hook shares the newest vehicle state with a render PROCESS (niced,
so that the GIL and a busy host never stall the mock's physics and telemetry), which draws a
frame every ``1 / sim.camera_rate_hz`` s and publishes it on 127.0.0.1:frame_port.  With
``--parent-pid`` the peer (and its renderer) end when that process dies, however it died.

Scenario clock, collisions and the ``truth`` records: :mod:`companion.sim.drivers.scene`.
Ground-truth log (JSON lines, ``t_s`` = ``time.monotonic()``): ``truth`` at 50 Hz,
``{"kind": "frame", "seq", "t_s", "t_world", "truth", "in_image", "visible", "render_ms"}`` per
frame, ``{"kind": "camera", ...}`` once and ``{"kind": "render_stats", ...}`` every second.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from companion.frames import PinholeCamera, quat_to_rot
from companion.sim.drivers.common import camera_from_profile


_N_SHARED = 13  # valid, t, t_world, pos(3), q(4), omega(3)


def render_main(cfg: dict, shared, stop, port_q, parent_pid: int) -> None:
    """The render process: at the camera rate, read the newest vehicle state from ``shared``, render,
    publish on the frame server, log a ``frame`` record.  Runs niced, so that the mock's physics and
    telemetry win the CPU on a busy host; exits when the parent goes away."""
    import os

    from companion.sim.drivers.lifetime import die_with_parent
    from companion.sim.render.frame_link import FrameServer

    die_with_parent(parent_pid)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, int(cfg.get("nice", 2)))  # absolute: the mock may run raised
    except OSError:
        pass
    server = FrameServer("127.0.0.1", cfg["frame_port"])  # first: the mock need not wait for the world
    port_q.put(server.port)
    log = open(cfg["truth_log"], "a", buffering=1, encoding="utf-8") if cfg.get("truth_log") else None
    try:
        loop = _RenderLoop(cfg, server, log)
        while not stop.is_set() and os.getppid() == parent_pid:
            loop.tick(shared)
    finally:
        server.close()
        if log is not None:
            log.close()


def _r2(b):
    return None if b is None else [round(float(x), 2) for x in b]


class _RenderLoop:
    """One camera tick at a time (:meth:`tick`): wait for the tick, skip ticks the host was too busy
    for (counted ``late``), and in demand mode skip rendering while the app has not taken the last
    frame and it is fresh (``not_rendered``: another frame would only burn the CPU the app's
    perception needs); else render the newest shared state, publish, log."""

    def __init__(self, cfg: dict, server, log):
        from companion.sim.render import Renderer
        from companion.sim.world import scenarios

        world = scenarios.build(cfg["scenario"], cfg["seed"])
        cam = PinholeCamera(cfg["fx"], cfg["fy"], cfg["cx"], cfg["cy"], cfg["width"], cfg["height"],
                            cfg["mount_pitch_deg"])
        self.renderer = Renderer(world, cam, seed=cfg["seed"], noise_std=cfg["noise_std"], exposure_s=cfg["exposure_s"])
        self.server, self.log = server, log
        self.period = 1.0 / cfg["rate_hz"]
        self.nxt = self.last_stats = time.monotonic()
        self.seq = self.late = self.not_rendered = 0
        self.demand = cfg.get("render_mode", "demand") == "demand"
        self.max_wait = 3.0 * self.period  # demand mode still renders when the pending frame is this old
        self.last_pub = 0.0
        self.render_ms: list[float] = []

    def tick(self, shared) -> None:
        now = time.monotonic()
        if now < self.nxt:
            time.sleep(min(0.05, self.nxt - now))
            return
        if now - self.nxt > self.period:
            skipped = int((now - self.nxt) / self.period)
            self.late += skipped
            self.nxt += skipped * self.period
        self.nxt += self.period
        with shared.get_lock():
            v = np.array(shared[:], float)
        if v[0] < 0.5:
            return
        if self.demand and self.seq > 0:
            consumed = self.server.consumed_seq()
            if consumed is None or (consumed < self.seq - 1 and now - self.last_pub < self.max_wait):
                self.not_rendered += 1
                return
        self._render(v)

    def _render(self, v: np.ndarray) -> None:
        tw, pos, q, omega = v[2], v[3:6], v[6:10], v[10:13]
        t0 = time.monotonic()
        res = self.renderer.render(tw, pos, quat_to_rot(q), omega, seq=self.seq)
        ms = (time.monotonic() - t0) * 1000.0
        self.server.publish(self.seq, t0, res.image_bgr, res.truth_box_xywh_px)
        self.last_pub = t0
        if self.log is not None:
            self.log.write(json.dumps({"kind": "frame", "seq": self.seq, "t_s": t0, "t_world": tw,
                                       "truth": _r2(res.truth_box_xywh_px), "in_image": _r2(res.in_image_box_xywh_px),
                                       "visible": round(res.visible_fraction, 3), "render_ms": round(ms, 2)},
                                      separators=(",", ":")) + "\n")
        self.render_ms.append(ms)
        self.seq += 1
        if t0 - self.last_stats >= 1.0 and self.log is not None:
            self.last_stats = t0
            self.log.write(json.dumps({"kind": "render_stats", "t_s": t0, "frames": self.seq, "late": self.late,
                                       "not_rendered": self.not_rendered, "mode": "demand" if self.demand else "all",
                                       "dropped": self.server.dropped, "clients": self.server.n_clients,
                                       "render_ms_mean": round(float(np.mean(self.render_ms[-60:])), 2)}) + "\n")


class SimCamera:
    """The extension: the physics hook shares the newest vehicle state with the render process,
    checks collisions and logs ground truth."""

    def __init__(self, mock, options: dict):
        import multiprocessing as mp
        import os

        from companion.sim.drivers.scene import Scene
        from companion.sim.world import scenarios

        profile = options.get("profile")
        if profile is None:
            from companion.config import load_profile
            profile = load_profile(options.get("profile_name", "outdoor"))
        self.mock = mock
        self.seed = int(options.get("seed", 0))
        self.world = scenarios.build(str(options.get("scenario", "park-run")), self.seed)
        self.camera = camera_from_profile(profile)
        self.rate_hz = float(options.get("camera_rate_hz", profile.sim.camera_rate_hz))
        path = options.get("truth_log")
        self._log = open(path, "a", buffering=1, encoding="utf-8") if path else None
        self.scene = Scene(self.world, mock.vehicle, write=self.write,
                           start_immediately=bool(options.get("start_immediately", False)))
        c = self.camera
        cfg = {"scenario": self.world.name, "seed": self.seed, "fx": c.fx_px, "fy": c.fy_px, "cx": c.cx_px,
               "cy": c.cy_px, "width": c.width_px, "height": c.height_px,
               "mount_pitch_deg": profile.sim.camera_mount_pitch_deg, "rate_hz": self.rate_hz,
               "noise_std": float(options.get("noise_std", 2.0)), "exposure_s": float(options.get("exposure_s", 0.008)),
               "frame_port": int(options.get("frame_port", 0)), "truth_log": path,
               "nice": int(options.get("render_nice", 2)), "render_mode": str(options.get("render_mode", "demand"))}
        ctx = mp.get_context("spawn")
        self._shared = ctx.Array("d", _N_SHARED, lock=True)
        self._stop = ctx.Event()
        port_q = ctx.Queue()
        self._proc = ctx.Process(target=render_main, args=(cfg, self._shared, self._stop, port_q, os.getpid()),
                                 name="sim-render", daemon=True)
        self._proc.start()
        self.port = int(port_q.get(timeout=60))
        self.write({"kind": "camera", "t_s": time.monotonic(), "scenario": self.world.name, "seed": self.seed,
                    "rate_hz": self.rate_hz, "width": c.width_px, "height": c.height_px,
                    "frame_port": self.port, "description": self.world.description})
        print(f"sim camera: {c.width_px}x{c.height_px} at {self.rate_hz:g} Hz (sim.camera_rate_hz) on "
              f"127.0.0.1:{self.port}, scenario {self.world.name} seed {self.seed}, rendered in process "
              f"{self._proc.pid}", file=sys.stderr, flush=True)

    def write(self, rec: dict) -> None:
        if self._log is not None:
            self._log.write(json.dumps(rec, separators=(",", ":")) + "\n")

    # called by the mock after every physics step (its thread): keep it cheap
    def hook(self, t: float, state, mode: str) -> None:
        tw = self.scene.after_physics(t, state, mode)
        with self._shared.get_lock():
            self._shared[:] = [1.0, t, tw, *map(float, state.position_ned_m), *map(float, state.q_frd_to_ned),
                               *map(float, state.omega_frd_radps)]

    def close(self) -> None:
        self._stop.set()
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        if self._log is not None:
            self._log.close()
            self._log = None


def attach(mock, options: dict):
    """Mock extension: ``--extension companion.sim.drivers.peer:attach`` with ``--ext-opt scenario=NAME
    seed=N frame_port=P truth_log=FILE [camera_rate_hz=HZ] [start_immediately=true]``."""
    import atexit

    cam = SimCamera(mock, options)
    atexit.register(cam.close)
    mock._sim_camera = cam  # keep a reference (and let tests reach it)
    return cam.hook


def main(argv: list[str] | None = None) -> int:
    import argparse

    from companion.sim.drivers.lifetime import die_with_parent
    from companion.sim.px4 import cli
    from companion.sim.world import scenarios

    p = argparse.ArgumentParser(prog="python -m companion.sim.drivers.peer", add_help=True,
                                description="simulator peer: mock PX4 + rotorpy + scenario + camera")
    p.add_argument("--scenario", default="park-run", choices=scenarios.SCENARIOS)
    p.add_argument("--frame-port", type=int, default=0)
    p.add_argument("--truth-log", default=None)
    p.add_argument("--camera-rate", type=float, default=None, help="Hz (default: the profile's sim.camera_rate_hz)")
    p.add_argument("--start-ned", default=None, metavar="N,E,D",
                   help="drone start position, m (default: the scenario's)")
    p.add_argument("--render", choices=("demand", "all"), default="demand",
                   help="demand (default): skip camera ticks while the app has not taken the last frame (it "
                        "still renders when that frame is 3 ticks old); all: render every tick")
    p.add_argument("--start-immediately", action="store_true",
                   help="scenario time starts now, not at the first OFFBOARD")
    p.add_argument("--parent-pid", type=int, default=None,
                   help="end when this process dies (companion sim passes its own pid)")
    p.add_argument("--priority", type=int, default=-10,
                   help="nice value of the mock (physics + telemetry), default -10 where permitted: a real "
                        "autopilot never stalls, so a busy host must not make the simulated one stall")
    args, rest = p.parse_known_args(argv)
    import os

    if args.parent_pid is not None:
        die_with_parent(args.parent_pid)

    try:
        os.setpriority(os.PRIO_PROCESS, 0, args.priority)
    except OSError:
        pass  # not permitted: run at the default priority
    seed = 0
    if "--seed" in rest:
        seed = int(rest[rest.index("--seed") + 1])
    world = scenarios.build(args.scenario, seed)
    start = [float(x) for x in world.drone_start_ned_m]
    if args.start_ned:
        try:
            start = [float(x) for x in args.start_ned.split(",")]
            assert len(start) == 3
        except (ValueError, AssertionError):
            raise SystemExit(f"peer: --start-ned {args.start_ned!r}: expected N,E,D in metres") from None
    ext = ["--vehicle", "rotorpy",
           "--vehicle-opt", f"position_ned_m={json.dumps(start)}",
           "--vehicle-opt", f"yaw_rad={world.drone_start_yaw_rad}",
           "--altitude", str(-start[2]),
           "--extension", "companion.sim.drivers.peer:attach",
           "--ext-opt", f"scenario={args.scenario}", "--ext-opt", f"seed={seed}",
           "--ext-opt", f"frame_port={args.frame_port}"]
    if args.truth_log:
        ext += ["--ext-opt", f"truth_log={args.truth_log}"]
    if args.camera_rate:
        ext += ["--ext-opt", f"camera_rate_hz={args.camera_rate}"]
    if args.start_immediately:
        ext += ["--ext-opt", "start_immediately=true"]
    ext += ["--ext-opt", f"render_mode={args.render}"]
    return cli.main(rest + ext)


if __name__ == "__main__":
    sys.exit(main())
