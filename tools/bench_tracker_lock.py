"""Predict rate while the tracker's template layer works: the app's old lock vs the two-phase update.

A perception-like thread feeds real frames (a sot sequence, the annotated box as the only
detection) to ``Tracker.update`` with the profile's template layer (CSRT when opencv-contrib is
there); the main thread calls ``predict`` at 100 Hz the way ``App._predict`` does (2 ms lock
timeout -> skipped).  ``app-lock``: the app holds its lock around ``update`` (before the fix);
``two-phase``: it does not (``Tracker.concurrent_predict``).  Prints done / skipped predicts and
the worst predict latency for both, and their ratio.

    python tools/bench_tracker_lock.py [--seq Crossing] [--seconds 6]
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import numpy as np

from companion.config import load_profile
from companion.eval.datasets import find_sequences
from companion.messages import BoxPrompt, Detections
from companion.tracking import Tracker


def run(seq, images, cfg, app_lock: bool, seconds: float) -> dict:
    tr = Tracker(cfg, None)
    lock = threading.Lock()
    h, w = images[0].shape[:2]

    def dets(i, t):
        return Detections(t, i, (w, h), seq.gt_xywh[i][None].astype(np.float32), np.ones(1, np.float32))

    t0 = time.monotonic()
    tr.start(images[0], dets(0, t0), BoxPrompt(seq.gt_xywh[0]))
    stop = threading.Event()
    n_upd = [0]
    upd_ms = []

    def worker():
        i = 1
        while not stop.is_set():
            k = i % len(images)
            a = time.perf_counter()
            if app_lock:
                with lock:
                    tr.update(images[k], dets(k, time.monotonic()))
            else:
                tr.update(images[k], dets(k, time.monotonic()))
            upd_ms.append(1e3 * (time.perf_counter() - a))
            n_upd[0] += 1
            i += 1

    th = threading.Thread(target=worker, daemon=True)
    th.start()
    done = skipped = 0
    worst = 0.0
    end = time.monotonic() + seconds
    nxt = time.monotonic()
    while time.monotonic() < end:
        nxt += 0.01
        a = time.perf_counter()
        if lock.acquire(timeout=0.002):
            try:
                tr.predict(time.monotonic(), np.zeros(3))
            finally:
                lock.release()
            done += 1
        else:
            skipped += 1
        worst = max(worst, time.perf_counter() - a)
        time.sleep(max(0.0, nxt - time.monotonic()))
    stop.set()
    th.join(5.0)
    return {"predicts_done": done, "skipped": skipped, "worst_predict_ms": 1e3 * worst,
            "updates": n_upd[0], "update_median_ms": float(np.median(upd_ms)) if upd_ms else float("nan")}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", default=str(Path(__file__).resolve().parents[1].parent / "shared/data/sot"))
    ap.add_argument("--seq", default="Crossing")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--profile", default="indoor")
    a = ap.parse_args()
    seq = find_sequences(a.dataset, [a.seq])[0]
    images = [seq.image(i) for i in range(min(60, len(seq)))]
    cfg = load_profile(a.profile).tracker
    res = {name: run(seq, images, cfg, lock, a.seconds) for name, lock in (("app-lock", True), ("two-phase", False))}
    for name, r in res.items():
        print(f"{name:10s} " + "  ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))
    o, n = res["app-lock"], res["two-phase"]
    print(f"predict rate ratio two-phase / app-lock: {n['predicts_done'] / max(1, o['predicts_done']):.1f}x "
          f"(of {n['predicts_done'] + n['skipped']} IMU ticks)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
