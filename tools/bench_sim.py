"""Simulator speed: renderer frames per second per scenario and frame size, physics steps per second.

    python tools/bench_sim.py [--frames 60] [--scenarios corridor park-run ...]

Median of per-frame times (robust to other processes on a shared machine); the 1-minute load
average is printed beside them, since timings on a busy 2-core host move by 2x.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np


def bench_render(name: str, W: int, H: int, n: int) -> float:
    from companion.frames import PinholeCamera, quat_from_euler_zyx, quat_to_rot
    from companion.sim.world import scenarios
    from companion.sim.render import Renderer

    s = W / 960.0
    cam = PinholeCamera(520 * s, 520 * s, W / 2, H / 2, W, H)
    w = scenarios.build(name, 0)
    r = Renderer(w, cam, seed=0)
    times = []
    for i in range(n):
        t = 0.1 * i
        R = quat_to_rot(quat_from_euler_zyx(0.05 * math.sin(t), -0.1, 0.2 * math.sin(0.3 * t)))
        pos = w.drone_start_ned_m + np.array([0.3 * t, 0.0, 0.0])
        t0 = time.perf_counter()
        r.render(t, pos, R, np.array([0.0, 0.4, 0.1]), seq=i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_physics(n: int = 2000) -> float:
    from companion.sim.vehicle.rotorpy_body import RotorpyVehicle

    v = RotorpyVehicle()
    rate = np.zeros(3)
    t0 = time.perf_counter()
    for _ in range(n):
        v.step(0.005, rate, 0.5)
    return n / (time.perf_counter() - t0)


def main() -> None:
    from companion.sim.world.scenarios import SCENARIOS

    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS))
    a = ap.parse_args()
    import cv2

    print(f"load average {os.getloadavg()[0]:.1f}, cv2 threads {cv2.getNumThreads()}, cpus {os.cpu_count()}")
    print(f"{'scenario':<12} {'544x960 ms':>10} {'fps':>6} {'x 60 Hz':>8} {'272x480 ms':>10} {'fps':>6} {'small/big':>9}")
    for name in a.scenarios:
        big = bench_render(name, 960, 544, a.frames)
        small = bench_render(name, 480, 272, a.frames)
        print(f"{name:<12} {big * 1e3:10.1f} {1 / big:6.1f} {1 / big / 60:8.2f} {small * 1e3:10.1f} {1 / small:6.1f} "
              f"{small / big:9.2f}")
    sps = bench_physics()
    print(f"physics: {sps:.0f} rotorpy steps/s at dt 5 ms = {sps * 0.005:.1f}x real time (attitude loop included)")


if __name__ == "__main__":
    main()
