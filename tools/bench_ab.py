#!/usr/bin/env python
"""Side-by-side speed of the tracking path of two source trees (e.g. main vs a branch), interleaved.

    python tools/bench_ab.py --tree A=/work/main --tree B=. [--rounds 20] [--chunk 15] [--json FILE]
    python tools/bench_ab.py --tree plain=. --tree 'malloc=.:MALLOC_MMAP_MAX_=0'   # same tree, env added
    python tools/bench_ab.py --tree A=/work/main --tree 'B=.:BENCH_AB_SET=tracker.lambda_dcf=0'  # a profile override

One worker process per tree (its own ``PYTHONPATH``, so each imports its own ``companion``), each
running the product's tracking path as the app does on every frame -- ``tracker.mask_box()``,
``perception.process(frame, mask)`` (with ``tracker.prepare(image, t_s)`` in a helper thread meanwhile
when the tree's tracker has it), ``tracker.update(image, detections)`` -- over the
first 60 frames of ``shared/data/sot/person11`` resized to 960x544 (the tracker started from the
annotated box, restarted at each pass), embedded detector of the ``indoor`` profile.  The parent
tells the workers in turn (A, B, A, B ...) to run ``--chunk`` frames, so a load spike from other
jobs hits both alike; per tree: median / p90 / min wall ms per frame, fps at the median, and the
median process CPU ms per frame (all threads), and the median thread CPU of ``prepare`` (the helper
thread, overlapped with the detector) and of ``update`` (after the detector: the serial tail).  A worker applies its tree's
``companion.runtime.configure_runtime`` when the tree has one (the product as installed).
A benchmark, not a test: read the ratio, not the absolute numbers, on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

SEQ = "person11"
N_FRAMES = 60
WH = (960, 544)


def _worker() -> int:
    import cv2
    import numpy as np

    from companion.config import load_profile

    prof = load_profile(os.environ.get("BENCH_AB_PROFILE", "indoor"))
    sets = [kv.partition("=") for kv in filter(None, os.environ.get("BENCH_AB_SET", "").split(";"))]
    if sets:  # profile overrides for this tree: --tree 'NAME=PATH:BENCH_AB_SET=tracker.lambda_dcf=0'
        prof = prof.with_overrides({k: json.loads(v) for k, _, v in sets})
    applied = None
    try:
        from companion.runtime import configure_runtime

        applied = configure_runtime(prof.perception.threads)
    except ImportError:
        pass
    from companion.frames import PinholeCamera
    from companion.messages import Frame
    from companion.perception import build_perception
    from companion.tracking import Tracker

    root = Path(os.environ["BENCH_AB_SHARED"]) / "data" / "sot" / SEQ
    files = sorted((root / "img").iterdir())[:N_FRAMES]
    gt = np.loadtxt(root / "groundtruth_rect.txt", delimiter=",")[:N_FRAMES]
    first = cv2.imread(str(files[0]))
    s = np.array([WH[0] / first.shape[1], WH[1] / first.shape[0]] * 2)
    imgs = [cv2.resize(cv2.imread(str(f)), WH, interpolation=cv2.INTER_AREA) for f in files]
    perc = build_perception(prof)
    trk = Tracker(prof.tracker, PinholeCamera.from_config(prof.camera))
    prepare = getattr(trk, "prepare", None)  # as the app's perception stage: overlapped with process()
    if hasattr(trk, "start"):  # the tree's face: start(image, detections, prompt) / update(image, detections)
        from companion.messages import BoxPrompt

        def start(img, d, box):
            return trk.start(img, d, BoxPrompt(box))

        update = trk.update
    else:  # a tree from before it: select_box(box, detections, image_bgr=) / update(detections, image_bgr=)
        def start(img, d, box):
            return trk.select_box(box, d, image_bgr=img)

        def update(img, d):
            return trk.update(d, image_bgr=img)
    pool = ThreadPoolExecutor(max_workers=1) if prepare is not None else None
    state = {"i": len(imgs)}

    def timed_prepare(image, t_s):
        c = time.thread_time()
        prepare(image, t_s)
        return time.thread_time() - c

    def frame():
        i = state["i"]
        if i >= len(imgs):  # (re)start on the annotated box of frame 0
            d = perc.process(Frame(t_s=0.0, seq=0, image_bgr=imgs[0]))
            start(imgs[0], d, gt[0] * s)
            i = 1
        state["i"] = i + 1
        fr = Frame(t_s=i / 30.0, seq=i, image_bgr=imgs[i])
        w0, c0 = time.perf_counter(), time.process_time()
        mask = trk.mask_box()
        fut = pool.submit(timed_prepare, fr.image_bgr, fr.t_s) if pool is not None and mask is not None else None
        d = perc.process(fr, mask)
        p_cpu = fut.result() if fut is not None else 0.0
        u0 = time.thread_time()
        update(fr.image_bgr, d)
        u_cpu = time.thread_time() - u0
        return time.perf_counter() - w0, time.process_time() - c0, p_cpu, u_cpu

    for _ in range(10):  # warm-up
        frame()
    print(json.dumps({"ready": True, "runtime": applied}), flush=True)
    for line in sys.stdin:
        n = int(line)
        if n <= 0:
            break
        out = [frame() for _ in range(n)]
        print(json.dumps({"wall": [o[0] for o in out], "cpu": [o[1] for o in out], "prep": [o[2] for o in out],
                          "upd": [o[3] for o in out]}), flush=True)
    return 0


def _stats(ws: list[float], cs: list[float], ps: list[float], us: list[float]) -> dict:
    ws, cs, ps, us = sorted(ws), sorted(cs), sorted(ps), sorted(us)
    med = ws[len(ws) // 2]
    return {"prepare_cpu_median_ms": round(1000 * ps[len(ps) // 2], 2),
            "update_cpu_median_ms": round(1000 * us[len(us) // 2], 2), "frames": len(ws), "median_ms": round(1000 * med, 2), "p90_ms": round(1000 * ws[int(0.9 * (len(ws) - 1))], 2),
            "min_ms": round(1000 * ws[0], 2), "fps_median": round(1.0 / med, 1),
            "cpu_median_ms": round(1000 * cs[len(cs) // 2], 2)}


def main(argv=None) -> int:
    if os.environ.get("BENCH_AB_WORKER"):
        return _worker()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", action="append", required=True,
                    help="NAME=PATH[:VAR=VALUE,...]: a source tree (and environment variables to add)")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--chunk", type=int, default=15, help="frames per turn")
    ap.add_argument("--profile", default="indoor")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    here = Path(__file__).resolve()
    shared = here.parents[2] / "shared"
    if not (shared / "data" / "sot" / SEQ).is_dir():
        shared = Path("/work/shared")
    workers = {}
    for spec in args.tree:
        name, _, rest = spec.partition("=")
        path, _, envs = rest.partition(":")
        env = dict(os.environ, PYTHONPATH=str(Path(path).resolve()), BENCH_AB_WORKER="1",
                   BENCH_AB_SHARED=str(shared), BENCH_AB_PROFILE=args.profile)
        for kv in filter(None, envs.split(",")):
            k, _, v = kv.partition("=")
            env[k] = v
        workers[name] = subprocess.Popen([args.python, str(here)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         text=True, env=env, cwd=str(Path(path).resolve()))
    info = {n: json.loads(w.stdout.readline()) for n, w in workers.items()}
    ws = {n: [] for n in workers}
    cs = {n: [] for n in workers}
    ps = {n: [] for n in workers}
    us = {n: [] for n in workers}
    load0 = os.getloadavg()
    try:
        for r in range(args.rounds):
            order = list(workers) if r % 2 == 0 else list(workers)[::-1]
            for n in order:
                w = workers[n]
                w.stdin.write(f"{args.chunk}\n")
                w.stdin.flush()
                res = json.loads(w.stdout.readline())
                ws[n] += res["wall"]
                cs[n] += res["cpu"]
                ps[n] += res["prep"]
                us[n] += res["upd"]
    finally:
        for w in workers.values():
            try:
                w.stdin.write("0\n")
                w.stdin.close()
            except OSError:
                pass
            w.wait(timeout=30)
    out = {"loadavg_start": list(load0), "loadavg_end": list(os.getloadavg()), "chunk": args.chunk,
           "rounds": args.rounds, "trees": {n: {"spec": s, "runtime": info[n].get("runtime"), **_stats(ws[n], cs[n], ps[n], us[n])}
                                            for n, s in zip(workers, args.tree)}}
    names = list(workers)
    if len(names) >= 2:
        a, b = out["trees"][names[0]], out["trees"][names[1]]
        out[f"{names[1]}_over_{names[0]}_median"] = round(b["median_ms"] / a["median_ms"], 3)
        out[f"{names[1]}_over_{names[0]}_cpu"] = round(b["cpu_median_ms"] / a["cpu_median_ms"], 3)
    text = json.dumps(out, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
