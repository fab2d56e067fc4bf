"""Does the live view slow the control loop?  `python tools/bench_liveview_loop.py [--seconds S]`.

Flies `companion run` against the simulator peer (tests/operator_harness.py), target not selected
(the loop ticks at controller.rate_hz all the same), and compares the app's own loop counters
(ticks/s, overruns = ticks started more than one period late) over S seconds with no viewer,
with N MJPEG viewers, and with none again; prints the stream's JPEG rate and size.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from operator_harness import Flight, free_port, write_profile  # noqa: E402


def viewer(url: str, stop: threading.Event, stats: dict) -> None:
    r = urllib.request.urlopen(url + "/stream.mjpg", timeout=10)
    while not stop.is_set():
        line = r.readline()
        if line.lower().startswith(b"content-length"):
            n = int(line.split(b":")[1])
            r.readline()
            r.read(n)
            stats["jpegs"] += 1
            stats["bytes"] += n
    r.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--viewers", type=int, default=3)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    with Flight(tmp, write_profile(tmp / "p.toml", free_port())) as f:
        f.wait(lambda: f.status()["detections_xywh_px"], 90, "detections")
        time.sleep(2.0)
        for label, n in (("no viewer", 0), (f"{a.viewers} viewers", a.viewers), ("no viewer", 0)):
            stop, stats = threading.Event(), {"jpegs": 0, "bytes": 0}
            ts = [threading.Thread(target=viewer, args=(f.url, stop, stats), daemon=True) for _ in range(n)]
            for t in ts:
                t.start()
            time.sleep(1.0)
            c0, t0 = f.status()["counters"], time.monotonic()
            j0 = stats["jpegs"]
            time.sleep(a.seconds)
            c1, dt = f.status()["counters"], time.monotonic() - t0
            stop.set()
            per_viewer = (stats["jpegs"] - j0) / dt / max(n, 1)
            size = stats["bytes"] / max(stats["jpegs"], 1) / 1024
            print(f"{label:>10}: loop {(c1['ticks'] - c0['ticks']) / dt:6.1f} ticks/s, "
                  f"{c1['overruns'] - c0['overruns']:3d} overruns in {dt:.0f} s"
                  + (f"; stream {per_viewer:.1f} JPEG/s per viewer, {size:.0f} kB each" if n else ""))
            for t in ts:
                t.join(timeout=5)
        f.stop_app()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
