#!/usr/bin/env python
"""A fixed replay of the app's tracking path, per-frame outputs written exactly (float.hex), so that
a speed change can be shown not to change what the tracker reports.

    python tools/replay_boxes.py --out A.jsonl [--sequences person11,boat5] [--frames 120] [--predicts 3]
    python tools/replay_boxes.py --compare A.jsonl B.jsonl      # exit 1 on any difference

Per frame, as the app and ``companion bench`` do: ``tracker.mask_box()``, ``tracker.prepare(image,
t_s)`` in a helper thread while ``perception.process(frame, mask)`` runs, then ``--predicts`` calls
of ``tracker.predict`` (a small synthetic gyro; the IMU-rate predicts that run between a frame's
capture and its update in the app, here after prepare() is done so the replay is deterministic),
then ``tracker.update(image, detections)``; ``--lead``: one predict just past the frame's time before
it is prepared (the real-time app: the IMU-rate predicts usually have passed a frame's capture time
when the perception worker takes it).  Frames of ``shared/data/sot`` resized to 960x544, the
tracker started from the first annotated box, embedded detector of ``--profile`` (default indoor).
Written per frame: state, box, measured box, score, velocity (hex floats: bit-exact comparison).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

WH = (960, 544)
DEFAULT_SEQS = "person11,boat5,Animal3,car16_1,BMX3"


def _hex(v):
    import numpy as np

    if v is None:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    return [float(x).hex() for x in a]


def replay(args) -> int:
    import cv2
    import numpy as np

    from companion.config import load_profile
    from companion.frames import PinholeCamera
    from companion.messages import BoxPrompt, Frame
    from companion.perception import build_perception
    from companion.tracking import Tracker

    prof = load_profile(args.profile)
    shared = Path(args.shared)
    perc = build_perception(prof)
    pool = ThreadPoolExecutor(max_workers=1)
    out = open(args.out, "w")
    t_all = time.perf_counter()
    for seq in args.sequences.split(","):
        root = shared / "data" / "sot" / seq
        files = sorted((root / "img").iterdir())[: args.frames]
        gt = np.loadtxt(root / "groundtruth_rect.txt", delimiter=",")[: len(files)]
        first = cv2.imread(str(files[0]))
        s = np.array([WH[0] / first.shape[1], WH[1] / first.shape[0]] * 2)
        trk = Tracker(prof.tracker, PinholeCamera.from_config(prof.camera))
        dt_s = 1.0 / 30.0
        for i, f in enumerate(files):
            img = cv2.resize(cv2.imread(str(f)), WH, interpolation=cv2.INTER_AREA)
            fr = Frame(t_s=i * dt_s, seq=i, image_bgr=img)
            if i == 0:
                d = perc.process(fr)
                est = trk.start(img, d, BoxPrompt((gt[0] - [1, 1, 0, 0]) * s))
            else:
                if args.lead:  # the state already past the frame's time when it is prepared (real time)
                    trk.predict(fr.t_s + 0.001, np.array([0.01, -0.02, 0.005]))
                mask = trk.mask_box()
                fut = pool.submit(trk.prepare, img, fr.t_s) if mask is not None else None
                d = perc.process(fr, mask)
                if fut is not None:
                    fut.result()
                for k in range(args.predicts):  # the IMU-rate predicts between capture and update
                    g = 0.05 * np.array([np.sin(0.3 * i + k), np.cos(0.2 * i), 0.1 * np.sin(i + 2 * k)])
                    trk.predict(fr.t_s + (k + 1) * dt_s / (args.predicts + 1), g)
                est = trk.update(img, d)
            out.write(json.dumps({"seq": seq, "i": i, "state": est.state.value, "box": _hex(est.box_xywh_px),
                                  "measured": _hex(est.measured_box_xywh_px), "score": float(est.score).hex(),
                                  "vel": _hex(est.velocity_pxps), "n_det": len(d)}) + "\n")
    out.close()
    pool.shutdown()
    print(f"wrote {args.out} in {time.perf_counter() - t_all:.1f} s", file=sys.stderr)
    return 0


def compare(a_path: str, b_path: str) -> int:
    a = [json.loads(x) for x in open(a_path)]
    b = [json.loads(x) for x in open(b_path)]
    worst = 0.0
    n_diff = 0
    first = None
    for ra, rb in zip(a, b):
        if ra != rb:
            n_diff += 1
            first = first or (ra, rb)
            for k in ("box", "measured", "vel"):
                if ra[k] and rb[k]:
                    d = max(abs(float.fromhex(x) - float.fromhex(y)) for x, y in zip(ra[k], rb[k]))
                    worst = max(worst, d)
    same_len = len(a) == len(b)
    print(json.dumps({"frames": len(a), "frames_b": len(b), "differing_frames": n_diff,
                      "max_abs_diff_px": worst, "identical": n_diff == 0 and same_len}))
    if first:
        print("first difference:", json.dumps(first[0]), "\n                 ", json.dumps(first[1]))
    return 0 if n_diff == 0 and same_len else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    ap.add_argument("--sequences", default=DEFAULT_SEQS)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--predicts", type=int, default=0)
    ap.add_argument("--lead", action="store_true", help="one predict just past the frame's time before prepare()")
    ap.add_argument("--profile", default="indoor")
    ap.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"))
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        ap.error("--out or --compare")
    if not (Path(args.shared) / "data" / "sot").is_dir():
        args.shared = "/work/shared"
    return replay(args)


if __name__ == "__main__":
    sys.exit(main())
