#!/usr/bin/env python
"""Side-by-side speed of the embedded backend's tracking path: before vs the shipped settings.

    python tools/bench_embedded_tracking.py [--seconds 20] [--threads 1] [--profile indoor] [--json FILE]

Both variants are built in this one process and timed INTERLEAVED (old, new, old, new ...) on the
same 544x960 frame, so a load spike from other jobs hits both alike; reported per variant: median,
min and p90 ms and fps of ``Perception.process`` for batch 1 (no mask) and the masked re-feed
(mask box given: the path the app runs while tracking), the process CPU time per frame (all threads;
less sensitive to other jobs than wall time), and the new/old ratios.

* ``old``: the whole target-masked frame stacked with the live frame (a 2-image backbone batch),
  full-frame proposals on every frame (the behaviour before the tracking-path work);
* ``new``: the profile's perception settings (``masked_crop``, ``masked_crop_margin_px``,
  ``full_search_every``): the masked copy as a crop of box + margin in the same call, concurrent
  with the live frame; gate-region proposals between full-frame searches.

Run with ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=100000000000`` like ``companion bench``
for the steadiest numbers.  A benchmark, not a test: the numbers depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def stats(ts: list[float]) -> dict:
    ts = sorted(ts)
    med = ts[len(ts) // 2]
    return {"runs": len(ts), "median_ms": round(1000 * med, 2), "min_ms": round(1000 * ts[0], 2),
            "p90_ms": round(1000 * ts[min(len(ts) - 1, int(0.9 * len(ts)))], 2),
            "fps_median": round(1.0 / med, 1), "fps_at_min": round(1.0 / ts[0], 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="total timing budget (all variants)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: the profile's perception.threads)")
    ap.add_argument("--profile", default="indoor")
    ap.add_argument("--json", default=None)
    ap.add_argument("--live-region", action="store_true", help="also time 'new+live_region' (opt-in: the live "
                                                              "backbone on the gate region between full searches)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import torch

    from companion.commands.bench import _frame_image, machine
    from companion.config import load_profile
    from companion.messages import Frame
    from companion.perception.base import DetectorPerception
    from companion.perception.embedded import EmbeddedDetector

    p = load_profile(args.profile).perception
    threads = args.threads or p.threads
    if threads > 0:
        torch.set_num_threads(threads)
    img, desc, mask_box = _frame_image()
    frame = Frame(t_s=0.0, seq=0, image_bgr=img)
    common = dict(feature_input_wh=(p.feature_input_width_px, p.feature_input_height_px),
                  proposal_long_side_px=p.proposal_long_side_px, device=p.device)
    variants = {
        "old": DetectorPerception(EmbeddedDetector(**common, masked_crop=False, full_search_every=1), p.max_detections),
        "new": DetectorPerception(EmbeddedDetector(**common, masked_crop=p.masked_crop,
                                                   masked_crop_margin_px=p.masked_crop_margin_px,
                                                   full_search_every=p.full_search_every,
                                                   live_region=p.live_region), p.max_detections),
    }
    if args.live_region:
        variants["new+live_region"] = DetectorPerception(EmbeddedDetector(
            **common, masked_crop=p.masked_crop, masked_crop_margin_px=p.masked_crop_margin_px,
            full_search_every=p.full_search_every, live_region=True), p.max_detections)
    cases = {"batch1_no_mask": None, "masked_refeed": mask_box}
    ts = {(v, c): [] for v in variants for c in cases}
    cpu = {(v, c): [] for v in variants for c in cases}  # process CPU time (all threads): load-robust
    for v, per in variants.items():  # warm-up (oneDNN primitives, allocations)
        for c, m in cases.items():
            for _ in range(2):
                per.process(frame, m)
    t_end = time.perf_counter() + args.seconds
    while time.perf_counter() < t_end or min(len(x) for x in ts.values()) < 5:
        for c, m in cases.items():
            for v, per in variants.items():
                c0, t0 = time.process_time(), time.perf_counter()
                per.process(frame, m)
                ts[(v, c)].append(time.perf_counter() - t0)
                cpu[(v, c)].append(time.process_time() - c0)
    out = {"command": "python tools/bench_embedded_tracking.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "machine": machine(), "image": desc, "mask_box_xywh_px": [float(x) for x in mask_box],
           "torch_threads": torch.get_num_threads(), "feature_input_wh": list(common["feature_input_wh"]),
           "new_settings": {"masked_crop": p.masked_crop, "masked_crop_margin_px": p.masked_crop_margin_px,
                            "live_region": p.live_region,
                            "full_search_every": p.full_search_every},
           "malloc_env": {k: os.environ.get(k) for k in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_")},
           "results": {}}
    for c in cases:
        row = {}
        for v in variants:
            st = stats(ts[(v, c)])
            st["cpu_ms_median"] = round(1000 * sorted(cpu[(v, c)])[len(cpu[(v, c)]) // 2], 2)
            row[v] = st
        o = row["old"]
        for v in variants:
            if v != "old":
                row[f"ratio_{v}_over_old_median"] = round(row[v]["median_ms"] / o["median_ms"], 3)
                row[f"ratio_{v}_over_old_min"] = round(row[v]["min_ms"] / o["min_ms"], 3)
        out["results"][c] = row
        for v in variants:
            st = row[v]
            print(f"{c:16s} {v:16s} median {st['median_ms']:6.1f} ms  min {st['min_ms']:5.1f}  p90 {st['p90_ms']:6.1f}  "
                  f"{st['fps_median']:5.1f} fps (at min {st['fps_at_min']:5.1f})  CPU {st['cpu_ms_median']:5.1f} ms"
                  + (f"  /old {row[f'ratio_{v}_over_old_median']:.2f}" if v != "old" else ""), file=sys.stderr)
    for per in variants.values():
        per.detector.close()
    text = json.dumps(out, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
