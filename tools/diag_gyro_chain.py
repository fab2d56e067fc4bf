"""Diagnose the gyro -> tracker chain, link by link, and print a verdict per link.

    python tools/diag_gyro_chain.py                      # links A-C (no flight, ~20 s)
    python tools/diag_gyro_chain.py --sim DIR            # + a short closed-loop sim into DIR (D, E)
    python tools/diag_gyro_chain.py --replay DIR         # E only, on an existing sim output DIR

Links (all in PX4 frames: body FRD, world NED; nose-down = negative pitch rate q):
A  vehicle:   rotorpy vehicle ``omega_frd_radps`` vs the finite difference of its attitude;
B  camera:    a static point projected before / after a nose-down pitch vs the EKF's
              gyro-compensated prediction (``PinholeCamera.gyro_frd_to_cam`` + rotation flow);
C  link:      the mock PX4 (a separate process) flying a KNOWN constant FRD rate vs what the app's
              ``AutopilotLink.imu()`` reads through MAVSDK over UDP (ATTITUDE / HIGHRES_IMU);
D  sim:       ``companion sim`` (corridor, oracle): the ImuSample gyro the app received vs the
              ground-truth body rates (truth.jsonl) per axis; the frame latency (capture t_s ->
              detections in the app);
E  replay:    the sim's true rates and true boxes through ``Tracker`` with the frame latency L:
              the prediction's error against each frame's true box at association, and the EKF
              velocity state (a latency bug shows as a velocity opposite to the gyro flow).

The constant-rate vehicle below is also what ``tests/test_gyro_chain.py`` gives the mock.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from companion.frames import (  # noqa: E402
    PinholeCamera, euler_zyx_from_quat, quat_conj, quat_from_euler_zyx, quat_mul, quat_normalize, quat_to_rot)
from companion.sim.vehicle import VehicleState  # noqa: E402


def verdict(name: str, ok: bool, detail: str) -> bool:
    print(f"[{'OK  ' if ok else 'FAIL'}] {name}: {detail}")
    return ok


# --------------------------------------------------------------------------- a known-rate vehicle
class ConstantRateVehicle:
    """Hovers in place while rotating at a fixed body rate ``rate_frd`` (rad/s, FRD), whatever it
    is commanded: a known input for the telemetry link.  Attitude q(t) = q0 * exp(omega t / 2)."""

    def __init__(self, rate_frd=(0.0, -0.3, 0.0), position_ned_m=(0.0, 0.0, -2.0), mass_kg=1.3,
                 hover_thrust_01=0.5):
        self.omega = np.asarray(rate_frd, float)
        self.pos = np.asarray(position_ned_m, float)
        self.mass_kg, self.hover_thrust_01 = float(mass_kg), float(hover_thrust_01)
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.t = 0.0

    def state(self) -> VehicleState:
        R = quat_to_rot(self.q)
        return VehicleState(t_s=self.t, position_ned_m=self.pos.copy(), velocity_ned_mps=np.zeros(3),
                            q_frd_to_ned=self.q.copy(), omega_frd_radps=self.omega.copy(),
                            specific_force_frd_mps2=R.T @ np.array([0.0, 0.0, -9.81]))

    def step(self, dt_s, rate_sp_frd_radps, thrust_01) -> VehicleState:
        a = float(np.linalg.norm(self.omega)) * dt_s
        if a > 0:
            ax = self.omega / np.linalg.norm(self.omega)
            self.q = quat_normalize(quat_mul(self.q, np.array([math.cos(a / 2), *(math.sin(a / 2) * ax)])))
        self.t += dt_s
        return self.state()


def make_constant_rate(options: dict) -> ConstantRateVehicle:
    """Mock factory: ``--vehicle tools.diag_gyro_chain:make_constant_rate --vehicle-opt rate_frd=[0,-0.3,0]``."""
    return ConstantRateVehicle(rate_frd=options.get("rate_frd", (0.0, -0.3, 0.0)),
                               position_ned_m=options.get("position_ned_m", (0.0, 0.0, -2.0)))


# --------------------------------------------------------------------------- A: vehicle
def vehicle_rates_vs_attitude(pitch_deg: float = -6.5, steps: int = 40, dt: float = 0.005):
    """(omega_frd, finite-difference FRD rate) pairs while the rotorpy vehicle pitches to ``pitch_deg``."""
    from companion.sim.px4.attitude import px4_rate_setpoint
    from companion.sim.vehicle.rotorpy_body import RotorpyVehicle

    v = RotorpyVehicle(position_ned_m=(0.0, 0.0, -1.5))
    q_sp = quat_from_euler_zyx(0.0, math.radians(pitch_deg), 0.0)
    prev, out = v.state(), []
    for _ in range(steps):
        s = v.step(dt, px4_rate_setpoint(v.state().q_frd_to_ned, q_sp), v.hover_thrust_01)
        dq = quat_mul(quat_conj(prev.q_frd_to_ned), s.q_frd_to_ned)
        out.append((s.omega_frd_radps.copy(), 2.0 * dq[1:] / dt))
        prev = s
    return out


def check_vehicle() -> bool:
    pairs = vehicle_rates_vs_attitude()[5:]
    w = np.array([p[0] for p in pairs])
    fd = np.array([p[1] for p in pairs])
    err = float(np.max(np.abs(w - fd)))
    ok = err < 0.05 and float(np.mean(w[:, 1])) < 0 and float(np.mean(fd[:, 1])) < 0
    return verdict("A vehicle omega_frd vs d(attitude)/dt", ok,
                   f"nose-down step: mean q {np.mean(w[:, 1]):+.3f} rad/s (attitude FD {np.mean(fd[:, 1]):+.3f}), "
                   f"max |diff| {err:.3f} rad/s")


# --------------------------------------------------------------------------- B: camera model / EKF
def camera_vs_ekf(cam: PinholeCamera, ekf_cfg, pitch_deg: float = -6.5, duration_s: float = 0.2):
    """(true dv, EKF-predicted dv) px of a static point ahead for a nose-down pitch at a constant rate."""
    from companion.tracking.ekf import BoxEkf

    p, c = np.array([[5.0, 0.3, -1.0]]), np.array([0.0, 0.0, -1.5])
    uv0 = cam.project_ned(p, c, quat_to_rot(quat_from_euler_zyx(0, 0, 0)))[0]
    uv1 = cam.project_ned(p, c, quat_to_rot(quat_from_euler_zyx(0, math.radians(pitch_deg), 0)))[0]
    e = BoxEkf(ekf_cfg, cam)
    e.init(np.array([uv0[0] - 10, uv0[1] - 10, 20, 20]))
    n = 20
    for _ in range(n):
        e.predict(duration_s / n, np.array([0.0, math.radians(pitch_deg) / duration_s, 0.0]))
    return float(uv1[1] - uv0[1]), float(e.box[1] + 10 - uv0[1])


def check_camera(profile) -> bool:
    cam = PinholeCamera.from_config(profile.camera)
    true_dv, ekf_dv = camera_vs_ekf(cam, profile.tracker.ekf)
    ok = true_dv < 0 and ekf_dv < 0 and abs(true_dv - ekf_dv) < 0.05 * abs(true_dv)
    return verdict("B camera projection vs EKF gyro prediction", ok,
                   f"6.5 deg nose-down: static point dv {true_dv:+.1f} px (UP < 0), EKF prediction {ekf_dv:+.1f} px")


# --------------------------------------------------------------------------- C: mock -> MAVSDK -> app
def free_udp_port() -> int:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def read_link_rates(rate_frd, seconds: float = 1.5, timeout_s: float = 30.0):
    """Start the mock flying ``rate_frd``; return (rates from AngularVelocityBody / HIGHRES_IMU via
    ``imu()`` (N, 3), pitch angles (rad, from the attitude quaternion) with their times)."""
    from companion.config import LinkConfig
    from companion.io.autopilot import AutopilotLink

    port = free_udp_port()
    cmd = [sys.executable, "-m", "companion.sim.px4", "--mavlink", f"udpout:127.0.0.1:{port}",
           "--vehicle", "tools.diag_gyro_chain:make_constant_rate", "--vehicle-opt", f"rate_frd={json.dumps(list(rate_frd))}"]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    link = AutopilotLink(LinkConfig(connect_url=f"udpin://127.0.0.1:{port}", autopilot_timeout_s=timeout_s))
    try:
        async def go():
            await link.connect()
            gyro, att = [], []
            t_end = time.monotonic() + seconds
            last = None
            while time.monotonic() < t_end:
                await asyncio.sleep(0.01)
                s = link.imu()
                if s is None or s.t_s == last:
                    continue
                last = s.t_s
                gyro.append(np.asarray(s.gyro_frd_radps, float))
                att.append((s.t_s, euler_zyx_from_quat(s.q_frd_to_ned)[1]))
            return np.array(gyro), att

        return asyncio.run(go())
    finally:
        link.close()
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def check_link() -> bool:
    ok_all = True
    for rate in ([0.0, -0.3, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.25]):
        g, att = read_link_rates(rate)
        if len(g) < 10:
            ok_all &= verdict(f"C mock->MAVSDK->imu() rate {rate}", False, f"only {len(g)} samples")
            continue
        m = np.median(g, axis=0)
        ok = bool(np.all(np.abs(m - np.asarray(rate)) < 0.02))
        extra = ""
        if rate[1] != 0 and len(att) > 5:
            t = np.array([a[0] for a in att]); p = np.unwrap([a[1] for a in att])
            slope = float(np.polyfit(t - t[0], p, 1)[0])
            extra = f"; pitch angle slope {slope:+.3f} rad/s"
            ok &= abs(slope - rate[1]) < 0.05
        ok_all &= verdict(f"C mock->MAVSDK->imu() rate {rate}", ok,
                          f"app reads gyro_frd median {np.round(m, 3).tolist()} from {len(g)} samples{extra}")
    return ok_all


# --------------------------------------------------------------------------- D: closed-loop sim
def run_closed_loop(out: Path, duration_s: float = 8.0) -> dict:
    """``companion sim`` (corridor, oracle, no video) recording the app's ImuSamples and the time each
    frame's detections reach the app (the runner's observer, wrapped here: a diagnostic only)."""
    from companion.sim.drivers import realtime as runner

    imu_rows, det_rows = [], []
    base = runner._Observer

    class Obs(base):
        def on_imu(self, imu):
            imu_rows.append((float(imu.t_s), *map(float, imu.gyro_frd_radps)))

        def on_detections(self, frame, dets):
            det_rows.append((float(frame.t_s), time.monotonic(), int(frame.seq)))
            super().on_detections(frame, dets)

    runner._Observer = Obs
    try:
        rep = runner.run_sim("indoor", "corridor", duration_s=duration_s, out_dir=out, perception="oracle",
                             video=False, echo=lambda *_: None)
    finally:
        runner._Observer = base
    (out / "diag_imu.json").write_text(json.dumps({"imu": imu_rows, "detections": det_rows}))
    return rep


def check_sim(out: Path) -> float:
    d = json.loads((out / "diag_imu.json").read_text())
    imu = np.array(d["imu"])
    tr = [json.loads(x) for x in open(out / "truth.jsonl") if '"truth"' in x and '"kind":"truth"' in x]
    tt = np.array([t["t_s"] for t in tr])
    om = np.array([t["omega"] for t in tr])
    m = (imu[:, 0] > tt[0]) & (imu[:, 0] < tt[-1])
    for k, ax in enumerate("pqr"):
        truth_k = np.interp(imu[m, 0], tt, om[:, k])
        app_k = imu[m, 1 + k]
        if np.std(truth_k) < 1e-4:
            verdict(f"D sim gyro axis {ax}", True, "no motion on this axis")
            continue
        slope = float(np.dot(truth_k, app_k) / np.dot(truth_k, truth_k))
        corr = float(np.corrcoef(truth_k, app_k)[0, 1])
        weak = float(np.std(truth_k)) < 0.05  # little motion: the profile's gyro noise dominates the correlation
        verdict(f"D sim ImuSample vs truth, axis {ax}", 0.8 < slope < 1.2 and (corr > 0.8 or weak),
                f"slope {slope:+.2f} (1 = same sign and size), correlation {corr:+.2f}, truth std "
                f"{np.std(truth_k):.3f} rad/s, {int(m.sum())} samples")
    det = np.array(d["detections"])
    lat = det[:, 1] - det[:, 0]
    print(f"      frame latency capture t_s -> detections in the app: median {1e3 * np.median(lat):.0f} ms, "
          f"p90 {1e3 * np.percentile(lat, 90):.0f} ms, max {1e3 * lat.max():.0f} ms")
    return float(np.median(lat))


# --------------------------------------------------------------------------- E: tracker replay
def replay_tracker(out: Path, latency_s: float, window_s=(-0.2, 1.5)):
    """Replay the sim's truth (rates, true boxes) through Tracker with frames ``latency_s`` late.
    Returns (max |prediction - true box| v at association, px; max |EKF velocity v| px/s)."""
    from companion.config import load_profile
    from companion.messages import BoxPrompt, Detections
    from companion.tracking.tracker import Tracker

    rows = [json.loads(x) for x in open(out / "truth.jsonl")]
    prof = load_profile(out / "profile.toml")
    cam = PinholeCamera.from_config(prof.camera)
    tr = [t for t in rows if t["kind"] == "truth"]
    fr = [t for t in rows if t["kind"] == "frame" and t["truth"]]
    tt, om = np.array([t["t_s"] for t in tr]), np.array([t["omega"] for t in tr])
    go = next(t["t_s"] for t in tr if t["mode"] == "OFFBOARD")

    def dets(f):
        return Detections(t_s=f["t_s"], frame_seq=f["seq"], image_size_wh_px=(cam.width_px, cam.height_px),
                          boxes_xywh_px=np.array([f["truth"]], np.float32), scores=np.ones(1, np.float32))

    trk = Tracker(prof.tracker, cam)
    start = [f for f in fr if f["t_s"] > go - 1.0][0]
    trk.start(None, dets(start), BoxPrompt(np.array(start["truth"])))
    queue = [f for f in fr if f["t_s"] > start["t_s"]]
    tau, errs, vels = start["t_s"], [], []
    while queue and tau < go + window_s[1]:
        tau += 0.01
        trk.predict(tau, np.array([np.interp(tau, tt, om[:, k]) for k in range(3)]))
        while queue and queue[0]["t_s"] + latency_s <= tau:
            f = queue.pop(0)
            pred = trk.ekf.box
            if hasattr(trk, "_motion_since"):
                pred[:2] -= trk._motion_since(f["t_s"])  # what association compares the frame with
            trk.update(None, dets(f))
            if go + window_s[0] < f["t_s"] < go + window_s[1]:
                errs.append((pred[1] + pred[3] / 2) - (f["truth"][1] + f["truth"][3] / 2))
                vels.append(trk.ekf.velocity[1])
    return float(np.max(np.abs(errs))), float(np.max(np.abs(vels)))


def check_replay(out: Path, latencies=(0.0, 0.05, 0.1, 0.2)) -> bool:
    ok = True
    for L in latencies:
        e, v = replay_tracker(out, L)
        ok &= verdict(f"E tracker replay, frames {1e3 * L:.0f} ms late", e < 10.0,
                      f"max |pred - true box| at association {e:.1f} px, max |EKF velocity v| {v:.0f} px/s")
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sim", type=Path, help="run a short closed-loop sim into this folder (D, E)")
    ap.add_argument("--replay", type=Path, help="replay an existing sim folder through the tracker (E)")
    ap.add_argument("--duration", type=float, default=8.0)
    a = ap.parse_args(argv)
    from companion.config import load_profile

    ok = True
    if a.replay is None:
        ok &= check_vehicle()
        ok &= check_camera(load_profile("indoor"))
        ok &= check_link()
    if a.sim is not None:
        a.sim.mkdir(parents=True, exist_ok=True)
        run_closed_loop(a.sim, a.duration)
        check_sim(a.sim)
        a.replay = a.sim
    if a.replay is not None:
        ok &= check_replay(a.replay)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
