"""Fast closed-loop harness for the visual controller (no real-time simulator, no MAVLink).

    python tools/tune_controller.py --scenario park-run            # outdoor profile
    python tools/tune_controller.py --scenario corridor            # indoor profile, stand-off
    python tools/tune_controller.py --scenario corridor --mode paper --set controller.standoff.gain_size_mps2=3

Loop (all in PX4 frames: world NED, body FRD):
* vehicle: point mass + linear drag, force along -body z = thrust_01 / hover * m g with a 50 ms motor
  lag, attitude under PX4's attitude P loop (6.5 / 6.5 / 2.8, rate limits 220 / 200 deg/s) and a
  20 ms first-order rate response — the same structure as PX4 (px4.md), 5 ms physics steps;
* target: a box (w x w x h, on the ground) moving on the scenario's path;
* camera: companion.frames.PinholeCamera from the profile, the box's 8 corners projected at the
  camera rate, Gaussian pixel noise, delivered after a latency (default one frame); the single
  true box is the detection;
* tracker: the real companion.tracking.Tracker (EKF predicted at IMU rate with the gyro, updated per
  frame), or ``--tracker hold`` (the last box, held);
* IMU: the true rates and attitude with the profile's sim noise (gyro, attitude);
* controller: companion.control.VisualController at the profile's rate, its command through
  companion.control.limits.sanitize, as in the app.

``--world sim`` takes the target's geometry and path, the start pose and the collision test
(walls included) from ``companion.sim.scenarios`` instead of the harness's own simple scenes.

``--detector loose`` mimics the embedded detector instead of the true box: the box's centre and
size off by a fraction of its size (``--loose-rel``, default 0.12: IoU ~0.6), a jump with probability
``--jump-prob`` per frame (a part of the target: 0.4-0.7 of its size, or a box with context: 1.3-1.8x,
shifted), a miss with ``--miss-prob``; combine with ``--camera-hz 5`` and ``--latency 0.15``.
The camera that renders uses ``sim.camera_mount_pitch_deg``, the controller ``camera.mount_pitch_deg``.

Metrics: in_view_frac (camera frames with the target's centre inside the image), tracked_frac,
min / final / mean-last-5-s distance (drone to the target's axis, horizontal, minus its half width),
max speed, max tilt, collision (clearance < 0.3 m below the target's top), crashed (altitude < 5 cm).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.config import load_profile  # noqa: E402
from companion.control import VisualController  # noqa: E402
from companion.control.limits import sanitize  # noqa: E402
from companion.frames import (  # noqa: E402
    GRAVITY_MPS2,
    PinholeCamera,
    quat_conj,
    quat_from_euler_zyx,
    quat_mul,
    quat_normalize,
    quat_to_rot,
    tilt_rad,
)
from companion.messages import Detections, ImuSample, TargetEstimate, TrackState  # noqa: E402


# --------------------------------------------------------------------------- vehicle
class Quad:
    """PX4-like attitude loop + point mass (see the module doc).  NED / FRD."""

    def __init__(self, p_ned, yaw_rad, mass_kg=1.3, hover=0.5, drag_per_s=0.35):
        self.p = np.array(p_ned, float)
        self.v = np.zeros(3)
        self.q = quat_from_euler_zyx(0.0, 0.0, yaw_rad)
        self.w = np.zeros(3)
        self.thrust = hover
        self.m, self.hover, self.drag = mass_kg, hover, drag_per_s
        self.P = np.array([6.5, 6.5, 2.8])
        self.rate_max = np.radians([220.0, 220.0, 200.0])

    def step(self, dt, q_sp, thrust_sp):
        q_err = quat_mul(quat_conj(self.q), q_sp)
        rate_sp = np.clip(2.0 * math.copysign(1.0, q_err[0]) * q_err[1:] * self.P, -self.rate_max, self.rate_max)
        self.w += min(1.0, dt / 0.02) * (rate_sp - self.w)
        self.q = quat_normalize(self.q + 0.5 * quat_mul(self.q, np.array([0.0, *self.w])) * dt)
        self.thrust += min(1.0, dt / 0.05) * (thrust_sp - self.thrust)
        R = quat_to_rot(self.q)
        acc = R @ np.array([0.0, 0.0, -self.thrust / self.hover * GRAVITY_MPS2]) + np.array([0, 0, GRAVITY_MPS2]) \
            - self.drag * self.v
        self.v += acc * dt
        self.p += self.v * dt


# --------------------------------------------------------------------------- scenarios
@dataclass
class Scenario:
    name: str
    profile: str
    duration_s: float
    size_wh_m: tuple[float, float]  # target width (= depth) and height
    drone_p0_ned: tuple[float, float, float]
    drone_yaw0: float

    def target(self, t: float) -> tuple[np.ndarray, float]:
        """Target ground point (NED) and heading at time t."""
        if self.name == "corridor":
            return np.array([10.0, 0.0, 0.0]), 0.0
        # park-run: a person 8 m ahead, speeds up to 7 m/s in 4 s and runs a weaving, curving path
        speed = 7.0 * min(1.0, t / 4.0)
        return _park_path(t), 0.0 if speed == 0 else _park_heading(t)


def _park_heading(t: float) -> float:
    return 0.6 * math.sin(0.35 * t) + 0.25 * math.sin(0.9 * t)  # rad: gentle S-curves, +-50 deg


_PARK_T = np.arange(0.0, 120.0, 0.01)


def _build_park():
    speed = 7.0 * np.minimum(1.0, _PARK_T / 4.0)
    h = np.array([_park_heading(t) for t in _PARK_T])
    v = np.stack([speed * np.cos(h), speed * np.sin(h)], 1)
    xy = np.cumsum(v * 0.01, axis=0) + np.array([8.0, 0.0])
    return xy


_PARK_XY = _build_park()


def _park_path(t: float) -> np.ndarray:
    i = min(int(t / 0.01), len(_PARK_XY) - 1)
    return np.array([_PARK_XY[i, 0], _PARK_XY[i, 1], 0.0])


SCENARIOS = {
    "corridor": Scenario("corridor", "indoor", 30.0, (0.6, 1.0), (0.0, 0.0, -1.5), 0.0),
    "park-run": Scenario("park-run", "outdoor", 30.0, (0.5, 1.75), (0.0, 0.0, -2.0), 0.0),
}


def target_corners(sc: Scenario, t: float) -> np.ndarray:
    c, yaw = sc.target(t)
    w, h = sc.size_wh_m
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1.0]])
    pts = np.array([[sx * w / 2, sy * w / 2, -z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, h)])
    return pts @ R.T + c


# --------------------------------------------------------------------------- run
def run(scenario: str = "park-run", profile=None, mode: str | None = None, tracker: str = "real",
        duration_s: float | None = None, noise_px: float = 2.0, seed: int = 0, drag_per_s: float = 0.35,
        overrides: dict | None = None, log_every: int = 0, camera_hz: float | None = None,
        latency_s: float | None = None, world: str = "own", detector: str = "true", loose_rel: float = 0.12,
        jump_prob: float = 0.08, miss_prob: float = 0.05) -> dict:
    sc = SCENARIOS[scenario]
    sim_world = None
    if world == "sim":  # the simulator's own scenario geometry (companion.sim.scenarios), no rendering
        from companion.sim.scenarios import build
        sim_world = build(scenario, seed)
    prof = load_profile(profile or sc.profile)
    if overrides:
        prof = prof.with_overrides(overrides)
    cc = prof.controller
    if mode:
        cc = cc.model_copy(update={"mode": mode})
    cam = PinholeCamera.from_config(prof.camera)
    cam_true = PinholeCamera.from_config(prof.camera, prof.sim.camera_mount_pitch_deg)  # the one that renders
    W, H = cam.width_px, cam.height_px
    ctrl = VisualController(cc, cam)
    rng = np.random.default_rng(seed)
    p0, yaw0 = sc.drone_p0_ned, sc.drone_yaw0
    if sim_world is not None:
        p0, yaw0 = sim_world.drone_start_ned_m, sim_world.drone_start_yaw_rad
    quad = Quad(p0, yaw0, cc.mass_kg, cc.hover_thrust_01, drag_per_s)

    def corners(t):
        return sim_world.target.world_vertices(t) if sim_world is not None else target_corners(sc, t)
    dur = duration_s or sc.duration_s
    dt_phys, dt_ctrl, dt_cam = 0.005, 1.0 / cc.rate_hz, 1.0 / (camera_hz or prof.sim.camera_rate_hz)
    latency = dt_cam if latency_s is None else latency_s

    def true_box(t):
        uv = cam_true.project_ned(corners(t), quad.p, quat_to_rot(quad.q))
        if not np.all(np.isfinite(uv)):
            return None, False
        x0, y0 = uv.min(0)
        x1, y1 = uv.max(0)
        cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        inside = 0 <= cx < W and 0 <= cy < H
        bx0, by0, bx1, by1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if not inside or bx1 - bx0 < 2 or by1 - by0 < 2:
            return None, inside
        return np.array([bx0, by0, bx1 - bx0, by1 - by0]), True

    trk = None
    box0, _ = true_box(0.0)
    if tracker == "real":
        from companion.tracking.tracker import Tracker
        trk = Tracker(prof.tracker, cam)
        trk.select_box(box0, Detections(0.0, 0, (W, H), box0[None].astype(np.float32), np.ones(1, np.float32)))
    held = {"box": box0, "t": 0.0, "seq": 0}
    pending = []  # (t_capture, detection box or None, seq), delivered ``latency`` after capture
    n_frames = n_in = n_tracked = n_ctrl = 0
    dist, speeds, tilts, log, thrusts, alts, ews = [], [], [], [], [], [], []
    t, next_ctrl, next_cam, seq = 0.0, 0.0, dt_cam, 0
    cmd_q, cmd_th = quad.q.copy(), cc.hover_thrust_01
    collision = crashed = False
    min_alt = math.inf
    while t < dur:
        if t >= next_cam - 1e-9:
            next_cam += dt_cam
            seq += 1
            b, inside = true_box(t)
            n_frames += 1
            n_in += int(inside)
            if b is not None and detector == "loose":
                b = _loose_box(b, rng, loose_rel, jump_prob, miss_prob)
            if b is not None:
                b = b + rng.normal(0, noise_px, 4)
                b[2:] = np.maximum(b[2:], 2.0)
            pending.append((t, b, seq))
        while pending and t >= pending[0][0] + latency - 1e-9:
            _deliver(trk, held, pending.pop(0), W, H)
        if t >= next_ctrl - 1e-9:
            next_ctrl += dt_ctrl
            gyro = quad.w + rng.normal(0, prof.sim.gyro_noise_radps, 3)
            dq = np.array([1.0, *rng.normal(0, 0.5 * prof.sim.attitude_noise_rad, 3)])  # small-angle noise
            imu = ImuSample(t, gyro, quat_normalize(quat_mul(quad.q, dq)))
            if trk is not None:
                est = trk.predict(t, gyro)
            else:
                hb = held["box"]
                st = TrackState.TRACKING if t - held["t"] < 0.2 else (TrackState.COASTING if t - held["t"] < 2 else TrackState.LOST)
                est = TargetEstimate(t, st, hb, np.zeros(2), 5.0, hb, held["seq"], t - held["t"])
            n_tracked += int(est.state == TrackState.TRACKING)
            n_ctrl += 1
            raw = ctrl.step(est, imu, t)
            cmd = sanitize(raw, cc.thrust_min_01, cc.thrust_max_01, cc.tilt_max_deg)
            if cmd is not None:
                cmd_q, cmd_th = np.asarray(cmd.q_frd_to_ned), cmd.thrust_01
            thrusts.append(cmd_th)
            ews.append(abs(float(raw.info.get("e_w_px", 0.0))))
            if log_every and int(round(t / dt_ctrl)) % log_every == 0:
                log.append({"t": round(t, 2), "state": est.state.value, "p": quad.p.round(2).tolist(),
                            "v": round(float(np.linalg.norm(quad.v)), 2), "thrust": round(cmd_th, 4),
                            **{k: round(v, 3) for k, v in raw.info.items() if isinstance(v, float)}})
        quad.step(dt_phys, cmd_q, cmd_th)
        t += dt_phys
        if sim_world is not None:
            c = sim_world.target.pose(t)[1]
            d = math.hypot(*(quad.p[:2] - c[:2])) - sim_world.target.radius_xy()
            hit = sim_world.collision(quad.p, t)
            if hit is not None:
                collision = collision or f"{hit} at t={t:.1f}s"
        else:
            c, _ = sc.target(t)
            d = math.hypot(*(quad.p[:2] - c[:2])) - sc.size_wh_m[0] / 2
        dist.append(d)
        speeds.append(float(np.linalg.norm(quad.v)))
        tilts.append(math.degrees(tilt_rad(quad.q)))
        if d < 0.3 and -quad.p[2] < sc.size_wh_m[1] + 0.3:
            collision = True
        if -quad.p[2] < 0.05:
            crashed = True
        min_alt = min(min_alt, float(-quad.p[2]))
        alts.append(float(-quad.p[2]))
    dist = np.array(dist)
    last = dist[-int(5.0 / dt_phys):]
    return {
        "scenario": scenario, "world": world, "profile": prof.name, "mode": cc.mode, "tracker": tracker, "duration_s": dur,
        "in_view_frac": n_in / max(n_frames, 1), "tracked_frac": n_tracked / max(n_ctrl, 1),
        "min_dist_m": float(dist.min()), "final_dist_m": float(dist[-1]), "last5s_mean_dist_m": float(last.mean()),
        "last5s_std_dist_m": float(last.std()), "max_speed_mps": float(max(speeds)), "max_tilt_deg": float(max(tilts)),
        "final_alt_m": float(-quad.p[2]), "min_alt_m": min_alt,
        "last5s_alt_std_m": float(np.std(alts[-int(5.0 / dt_phys):])),
        "last5s_ew_mean_px": float(np.mean(ews[-int(5.0 * cc.rate_hz):])),
        "thrust_std": float(np.std(thrusts)), "thrust_step_rms": float(np.sqrt(np.mean(np.diff(thrusts) ** 2))), "collision": collision, "crashed": crashed, "log": log,
    }


def _loose_box(b, rng, rel, jump_prob, miss_prob):
    """The embedded detector's box for the true box b (see the module doc); None = a miss."""
    if rng.random() < miss_prob:
        return None
    x, y, w, h = b
    cx, cy = x + w / 2, y + h / 2
    sw, sh = np.exp(rng.normal(0, rel, 2))
    cx, cy = cx + rng.normal(0, rel) * w, cy + rng.normal(0, rel) * h
    if rng.random() < jump_prob:
        k = rng.uniform(0.4, 0.7) if rng.random() < 0.5 else rng.uniform(1.3, 1.8)
        sw, sh = sw * k, sh * k
        cx, cy = cx + rng.uniform(-0.3, 0.3) * w, cy + rng.uniform(-0.3, 0.3) * h
    w, h = w * sw, h * sh
    return np.array([cx - w / 2, cy - h / 2, w, h])


def _deliver(trk, held, pending, W, H):
    t_cap, b, seq = pending
    if trk is not None:
        boxes = np.zeros((0, 4), np.float32) if b is None else b[None].astype(np.float32)
        trk.update(Detections(t_cap, seq, (W, H), boxes, np.ones(len(boxes), np.float32)))
    elif b is not None:
        held.update(box=b, t=t_cap, seq=seq)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="park-run")
    ap.add_argument("--profile", default=None, help="profile name or path (default: the scenario's)")
    ap.add_argument("--mode", choices=["paper", "standoff"], default=None)
    ap.add_argument("--tracker", choices=["real", "hold"], default="real")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--noise-px", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--camera-hz", type=float, default=None, help="default: the profile's sim.camera_rate_hz")
    ap.add_argument("--latency", type=float, default=None, help="detection latency, s (default one frame)")
    ap.add_argument("--world", choices=["own", "sim"], default="own",
                    help="sim: the target, its path and the walls of companion.sim.scenarios (same seed)")
    ap.add_argument("--drag", type=float, default=0.35, help="linear drag, 1/s")
    ap.add_argument("--detector", choices=["true", "loose"], default="true")
    ap.add_argument("--loose-rel", type=float, default=0.12)
    ap.add_argument("--jump-prob", type=float, default=0.08)
    ap.add_argument("--miss-prob", type=float, default=0.05)
    ap.add_argument("--set", action="append", default=[], metavar="dotted.key=value")
    ap.add_argument("--log-every", type=int, default=0, help="print the state every N controller steps")
    a = ap.parse_args(argv)
    over = {}
    for kv in a.set:
        k, v = kv.split("=", 1)
        over[k] = json.loads(v) if v[:1] in "-0123456789[{tf\"" else v
    r = run(a.scenario, a.profile, a.mode, a.tracker, a.duration, a.noise_px, a.seed, a.drag, over, a.log_every, a.camera_hz, a.latency, a.world,
          a.detector, a.loose_rel, a.jump_prob, a.miss_prob)
    for row in r.pop("log"):
        print(json.dumps(row))
    print(json.dumps(r, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
