"""The simulator peer process: the mock PX4 (MAVLink) + the rotorpy vehicle + a scenario + the
synthetic camera + the frame server + a ground-truth log.

Run (``companion sim`` does this for you)::

    python -m companion.sim.peer --scenario park-run --seed 0 --profile P.toml \\
        --mavlink udpout:127.0.0.1:14540 --frame-port 5600 --truth-log truth.jsonl --log px4.jsonl

Every other flag goes to :mod:`companion.sim.mock_px4` unchanged.  The camera is a mock extension
(:func:`attach`): the physics hook stores the newest vehicle state, a render thread draws a frame
from it every ``1 / sim.camera_rate_hz`` s and publishes it on 127.0.0.1:frame_port.

Scenario time: t = 0 at the first physics step in OFFBOARD (the target waits for the drone), so a
seed gives the same target path whatever the app's start-up took.  Collisions with the scenario's
bodies and walls are checked at 50 Hz and crash the vehicle (``VehicleState.crashed``).

Ground-truth log (JSON lines, ``t_s`` = ``time.monotonic()``):
``{"kind": "truth", "t_s", "t_world", "mode", "pos", "vel", "q", "omega", "crashed", "on_ground",
"target_pos", "target_speed", "collision"}`` at 50 Hz, ``{"kind": "frame", "seq", "t_s", "t_world",
"truth", "in_image", "visible", "render_ms"}`` per frame, ``{"kind": "camera", ...}`` once and
``{"kind": "render_stats", ...}`` every second.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np

from companion.frames import PinholeCamera, quat_to_rot


def camera_from_profile(profile) -> PinholeCamera:
    c = profile.camera
    return PinholeCamera(c.fx_px, c.fy_px, c.cx_px, c.cy_px, c.width_px, c.height_px, profile.sim.camera_mount_pitch_deg)


class SimCamera:
    """The extension's state: latest vehicle state in, frames out."""

    def __init__(self, mock, options: dict):
        from companion.sim import scenarios
        from companion.sim.frame_link import FrameServer
        from companion.sim.render import Renderer

        profile = options.get("profile")
        if profile is None:
            from companion.config import load_profile
            profile = load_profile(options.get("profile_name", "outdoor"))
        self.mock = mock
        self.seed = int(options.get("seed", 0))
        self.world = scenarios.build(str(options.get("scenario", "park-run")), self.seed)
        self.camera = camera_from_profile(profile)
        self.rate_hz = float(options.get("camera_rate_hz", profile.sim.camera_rate_hz))
        self.renderer = Renderer(self.world, self.camera, seed=self.seed,
                                 noise_std=float(options.get("noise_std", 2.0)),
                                 exposure_s=float(options.get("exposure_s", 0.008)))
        self.server = FrameServer("127.0.0.1", int(options.get("frame_port", 0)))
        path = options.get("truth_log")
        self._log = open(path, "a", buffering=1, encoding="utf-8") if path else None
        self._log_lock = threading.Lock()
        self._lock = threading.Lock()
        self._latest = None  # (t, state, mode)
        self.t_go: float | None = None
        self.immediate = bool(options.get("start_immediately", False))
        self._steps = 0
        self._last_truth_t = -1.0
        self.frames = 0
        self.late = 0
        self._render_ms: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._render_loop, name="sim-render", daemon=True)
        self.write({"kind": "camera", "t_s": time.monotonic(), "scenario": self.world.name, "seed": self.seed,
                    "rate_hz": self.rate_hz, "width": self.camera.width_px, "height": self.camera.height_px,
                    "frame_port": self.server.port, "description": self.world.description})
        print(f"sim camera: {self.camera.width_px}x{self.camera.height_px} at {self.rate_hz:g} Hz "
              f"(sim.camera_rate_hz) on 127.0.0.1:{self.server.port}, scenario {self.world.name} seed {self.seed}",
              file=sys.stderr, flush=True)
        self._thread.start()

    def write(self, rec: dict) -> None:
        if self._log is not None:
            with self._log_lock:
                self._log.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def t_world(self, t: float) -> float:
        if self.t_go is None:
            return 0.0
        return t - self.t_go

    # called by the mock after every physics step (its thread): keep it cheap
    def hook(self, t: float, state, mode: str) -> None:
        if self.t_go is None and (mode == "OFFBOARD" or self.immediate):
            self.t_go = t
        with self._lock:
            self._latest = (t, state, mode)
        self._steps += 1
        if t - self._last_truth_t < 0.02:
            return
        self._last_truth_t = t
        tw = self.t_world(t)
        hit = None
        if not state.crashed:
            hit = self.world.collision(state.position_ned_m, tw)
            if hit is not None and hasattr(self.mock.vehicle, "crash"):
                self.mock.vehicle.crash(f"collided with {hit}")
        tgt = self.world.target
        p, _ = tgt.path.at(tw)
        self.write({"kind": "truth", "t_s": t, "t_world": tw, "mode": mode,
                    "pos": [round(float(x), 4) for x in state.position_ned_m],
                    "vel": [round(float(x), 4) for x in state.velocity_ned_mps],
                    "q": [round(float(x), 5) for x in state.q_frd_to_ned],
                    "omega": [round(float(x), 4) for x in state.omega_frd_radps],
                    "crashed": bool(state.crashed), "on_ground": bool(state.on_ground),
                    "target_pos": [round(float(x), 4) for x in tgt.centre(tw)],
                    "target_speed": round(tgt.path.speed_at(tw), 3), "collision": hit})

    def _render_loop(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        last_stats = nxt
        seq = 0
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                time.sleep(nxt - now)
                continue
            if now - nxt > period:
                skipped = int((now - nxt) / period)
                self.late += skipped
                nxt += skipped * period
            nxt += period
            with self._lock:
                latest = self._latest
            if latest is None:
                continue
            t, s, _mode = latest
            t0 = time.monotonic()
            tw = self.t_world(t)
            res = self.renderer.render(tw, s.position_ned_m, quat_to_rot(s.q_frd_to_ned), s.omega_frd_radps, seq=seq)
            ms = (time.monotonic() - t0) * 1000.0
            self.server.publish(seq, t0, res.image_bgr, res.truth_box_xywh_px)
            r = (lambda b: None if b is None else [round(float(x), 2) for x in b])
            self.write({"kind": "frame", "seq": seq, "t_s": t0, "t_world": tw, "truth": r(res.truth_box_xywh_px),
                        "in_image": r(res.in_image_box_xywh_px), "visible": round(res.visible_fraction, 3),
                        "render_ms": round(ms, 2)})
            self._render_ms.append(ms)
            seq += 1
            self.frames = seq
            if t0 - last_stats >= 1.0:
                last_stats = t0
                self.write({"kind": "render_stats", "t_s": t0, "frames": self.frames, "late": self.late,
                            "dropped": self.server.dropped, "clients": self.server.n_clients,
                            "render_ms_mean": round(float(np.mean(self._render_ms[-60:])), 2)})

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.server.close()


def attach(mock, options: dict):
    """Mock extension: ``--extension companion.sim.peer:attach`` with ``--ext-opt scenario=NAME
    seed=N frame_port=P truth_log=FILE [camera_rate_hz=HZ] [start_immediately=true]``."""
    import atexit

    cam = SimCamera(mock, options)
    atexit.register(cam.close)
    mock._sim_camera = cam  # keep a reference (and let tests reach it)
    return cam.hook


def main(argv: list[str] | None = None) -> int:
    import argparse

    from companion.sim import mock_px4, scenarios

    p = argparse.ArgumentParser(prog="python -m companion.sim.peer", add_help=True,
                                description="simulator peer: mock PX4 + rotorpy + scenario + camera")
    p.add_argument("--scenario", default="park-run", choices=scenarios.SCENARIOS)
    p.add_argument("--frame-port", type=int, default=0)
    p.add_argument("--truth-log", default=None)
    p.add_argument("--camera-rate", type=float, default=None, help="Hz (default: the profile's sim.camera_rate_hz)")
    args, rest = p.parse_known_args(argv)
    seed = 0
    if "--seed" in rest:
        seed = int(rest[rest.index("--seed") + 1])
    world = scenarios.build(args.scenario, seed)
    start = [float(x) for x in world.drone_start_ned_m]
    ext = ["--vehicle", "companion.sim.rotorpy_vehicle:make",
           "--vehicle-opt", f"position_ned_m={json.dumps(start)}",
           "--vehicle-opt", f"yaw_rad={world.drone_start_yaw_rad}",
           "--altitude", str(-start[2]),
           "--extension", "companion.sim.peer:attach",
           "--ext-opt", f"scenario={args.scenario}", "--ext-opt", f"seed={seed}",
           "--ext-opt", f"frame_port={args.frame_port}"]
    if args.truth_log:
        ext += ["--ext-opt", f"truth_log={args.truth_log}"]
    if args.camera_rate:
        ext += ["--ext-opt", f"camera_rate_hz={args.camera_rate}"]
    return mock_px4.main(rest + ext)


if __name__ == "__main__":
    sys.exit(main())
