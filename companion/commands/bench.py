"""`companion bench [--out FILE] [--backends ...] [--seconds S]`: perception speed on this machine.

For each backend: ms per 544x960 frame through ``Perception.process`` with batch 1 (no mask) and
with the 2-image batch (live frame + target-masked copy, the paper's re-feed; embedded: the profile's
tracking path -- masked crop, gate-region proposals -- next to the legacy whole-masked-frame batch), the cost of the
multi-scale feature sampling for 30 and 300 boxes, and the process's peak memory (RSS).  Each
backend runs in its own subprocess so that its peak RSS is its own.  FastSAM / ONNX run with random
weights (speed does not depend on the weights).  Output: JSON with the machine description.
Backends: embedded, fastsam-s, fastsam-x, onnx-s, onnx-x (onnx-*: exported on the fly to a temp dir).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

DEFAULT_BACKENDS = ("embedded", "fastsam-s", "onnx-s", "fastsam-x")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="time the perception backends (ms per 544x960 frame, memory) as JSON")
    p.add_argument("--out", default=None, help="write the JSON here (default: stdout only)")
    p.add_argument("--backends", nargs="+", default=list(DEFAULT_BACKENDS),
                   help=f"any of embedded, fastsam-s, fastsam-x, onnx-s, onnx-x (default: {' '.join(DEFAULT_BACKENDS)})")
    p.add_argument("--seconds", type=float, default=5.0, help="timing budget per measurement (at least 3 runs)")
    p.add_argument("--profile", default="indoor", help="profile whose perception section is used (sizes, thresholds)")
    p.add_argument("--threads", type=int, default=0, help="torch / ONNX Runtime threads (0: the profile's perception.threads)")
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: run one backend, print JSON
    p.set_defaults(func=run)


def machine() -> dict:
    import cv2
    import torch

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        import onnxruntime as ort

        ort_v = ort.__version__
    except ImportError:
        ort_v = None
    return {"cpu": cpu, "cores": os.cpu_count(), "cores_usable": len(os.sched_getaffinity(0)),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "cuda": torch.cuda.is_available(),
            "opencv": cv2.__version__, "onnxruntime": ort_v, "python": platform.python_version(),
            "platform": platform.platform(), "loadavg": list(os.getloadavg()),
            "gpu": None, "note": "no GPU lent to this machine: GPU timings not measured here"}


def _frame_image():
    """A real 544x960 frame when the shared data is there (proposal counts depend on content), else synthetic."""
    from pathlib import Path

    import cv2
    import numpy as np

    root = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sot" / "person11" / "img"
    if root.is_dir():
        files = sorted(root.iterdir())
        img = cv2.imread(str(files[min(10, len(files) - 1)]))
        if img is not None:
            return cv2.resize(img, (960, 544), interpolation=cv2.INTER_AREA), "sot/person11 frame 11 resized", \
                np.array([274, 130, 26, 47], np.float32)
    rng = np.random.default_rng(0)
    img = np.full((544, 960, 3), 110, np.uint8)
    for _ in range(60):
        x, y = rng.integers(0, 900), rng.integers(0, 500)
        cv2.rectangle(img, (int(x), int(y)), (int(x + rng.integers(10, 120)), int(y + rng.integers(10, 120))),
                      tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
    return img, "synthetic rectangles", np.array([400, 200, 80, 120], np.float32)


def _sequence(n: int = 60):
    """The first ``n`` frames of sot/person11 resized to 960x544 and its first annotated box there,
    or None without the shared data."""
    from pathlib import Path

    import cv2
    import numpy as np

    root = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "sot" / "person11"
    try:
        files = sorted((root / "img").iterdir())[:n]
        box = np.loadtxt(root / "groundtruth_rect.txt", delimiter=",", max_rows=1)
    except OSError:
        return None
    imgs = [cv2.imread(str(f)) for f in files]
    if not imgs or any(im is None for im in imgs):
        return None
    sx, sy = 960 / imgs[0].shape[1], 544 / imgs[0].shape[0]
    imgs = [cv2.resize(im, (960, 544), interpolation=cv2.INTER_AREA) for im in imgs]
    return imgs, np.array([box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy], np.float32), \
        f"sot/person11 frames 1-{len(imgs)} resized to 960x544"


def _tracking_loop(prof, perc, seconds: float) -> dict:
    """The app's per-frame tracking path (``app/perception_worker.py``): ``tracker.mask_box()`` ->
    ``perception.process(frame, mask)`` with ``tracker.prepare(image, t_s)`` (the template
    layer's work) in a helper thread meanwhile -> ``tracker.update(image, detections)``, over a real
    sequence (restarted from its first annotated box at each pass), timed per frame and per stage
    (ms, medians)."""
    from concurrent.futures import ThreadPoolExecutor

    from companion.frames import PinholeCamera
    from companion.messages import BoxPrompt, Frame
    from companion.tracking import Tracker

    seq = _sequence()
    if seq is None:
        img, desc, box = _frame_image()
        imgs, desc = [img] * 30, desc + " (repeated)"
    else:
        imgs, box, desc = seq
    trk = Tracker(prof.tracker, PinholeCamera.from_config(prof.camera))
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker-pixels")

    def prepare(image, t_s):
        t, c = time.perf_counter(), time.thread_time()
        trk.prepare(image, t_s)
        return time.perf_counter() - t, time.thread_time() - c

    rows = []
    i, n_warm = len(imgs), 5
    t_end = None
    while t_end is None or time.perf_counter() < t_end or len(rows) < len(imgs):
        if i >= len(imgs):
            d = perc.process(Frame(t_s=0.0, seq=0, image_bgr=imgs[0]))
            trk.start(imgs[0], d, BoxPrompt(box))
            i = 1
        row = _timed_frame(trk, perc, pool, prepare, Frame(t_s=i / 30.0, seq=i, image_bgr=imgs[i]))
        i += 1
        if n_warm > 0:
            n_warm -= 1
            if n_warm == 0:
                t_end = time.perf_counter() + seconds
            continue
        rows.append(row)
        if len(rows) >= 3000:
            break
    pool.shutdown(wait=True)
    return _tracking_summary(rows, desc)


def _timed_frame(trk, perc, pool, prepare, frame) -> dict:
    """One frame of the tracking path, timed per stage (wall and CPU seconds)."""
    t0, c0 = time.perf_counter(), time.process_time()
    mask = trk.mask_box()
    fut = pool.submit(prepare, frame.image_bgr, frame.t_s) if mask is not None else None
    d = perc.process(frame, mask)
    t_prep, c_prep = fut.result() if fut is not None else (0.0, 0.0)
    t1, u1 = time.perf_counter(), time.thread_time()
    est = trk.update(frame.image_bgr, d)
    t2, c2, u2 = time.perf_counter(), time.process_time(), time.thread_time()
    return {**perc.last_stages, "tracker_prepare_s": t_prep, "tracker_prepare_cpu_s": c_prep,
            "process_and_prepare_s": t1 - t0, "tracker_update_s": t2 - t1,
            "tracker_update_cpu_s": u2 - u1, "frame_s": t2 - t0,
            "frame_cpu_s": c2 - c0,
            "tracking": float(est.state.value == "tracking")}


def _tracking_summary(rows: list[dict], desc: str) -> dict:
    """Medians per frame and per stage, over all frames and split by full search / gate region."""
    import numpy as np

    ms = np.array([r["frame_s"] for r in rows]) * 1000
    med = float(np.median(ms))

    def stages(sel):
        keys = sorted({k for r in sel for k in r if k.endswith("_s") and k != "frame_s"})
        return {k[:-2] + "_ms": round(1000 * float(np.median([r[k] for r in sel if k in r])), 2) for k in keys}

    full = [r for r in rows if r.get("full_search")]
    region = [r for r in rows if not r.get("full_search")]
    return {"sequence": desc, "frames": len(rows), "median_ms": round(med, 2),
            "p90_ms": round(float(np.percentile(ms, 90)), 2), "min_ms": round(float(ms.min()), 2),
            "fps_median": round(1000.0 / med, 1), "tracked_share": round(float(np.mean([r["tracking"] for r in rows])), 3),
            "full_search_share": round(len(full) / len(rows), 3),
            "stages_median_ms": {"all_frames": stages(rows), "full_search_frames": stages(full),
                                 "gate_region_frames": stages(region)},
            "note": "stages overlap: proposals run in the detector's worker thread while its backbone passes "
                    "run, tracker_prepare (the template layer) in a helper thread meanwhile; tracker_update (the "
                    "learned layer, association) follows. *_ms: wall; *_cpu_ms: the stage's thread CPU (its work, "
                    "whatever the load); frame_cpu_ms: the process's CPU per frame, all threads"}


def _time(fn, seconds: float, min_runs: int = 3) -> dict:
    fn()  # warm-up (allocations, oneDNN primitives)
    ts = []
    t_end = time.perf_counter() + seconds
    while len(ts) < min_runs or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        if len(ts) >= 1000:
            break
    ts.sort()
    return {"runs": len(ts), "median_ms": round(1000 * ts[len(ts) // 2], 2),
            "p90_ms": round(1000 * ts[min(len(ts) - 1, int(0.9 * len(ts)))], 2), "min_ms": round(1000 * ts[0], 2)}


def _one(name: str, args) -> dict:
    import resource

    import torch

    from companion.config import load_profile
    from companion.messages import Frame
    from companion.runtime import configure_runtime

    prof = load_profile(args.profile)
    threads = args.threads or prof.perception.threads  # --threads wins, else the profile's perception.threads
    if threads > 0:
        prof = prof.with_overrides({"perception.threads": threads})
    runtime = configure_runtime(threads)  # what the product applies (build_perception does the same)
    img, img_desc, mask_box = _frame_image()
    res: dict = {"backend": name, "image": img_desc, "frame_wh": [960, 544], "torch_threads": torch.get_num_threads(),
                 "runtime": runtime}
    t0 = time.perf_counter()
    perc = _build_backend(name, prof, threads, res)
    res["build_s"] = round(time.perf_counter() - t0, 2)
    frame = Frame(t_s=0.0, seq=0, image_bgr=img)
    last = {}

    def b1():
        last["d"] = perc.process(frame)

    def b2():
        last["d2"] = perc.process(frame, mask_box)

    res["batch1_no_mask"] = _time(b1, args.seconds)
    res["batch2_masked_refeed"] = _time(b2, args.seconds)
    res["batch2_fps"] = round(1000.0 / res["batch2_masked_refeed"]["median_ms"], 1)
    if name == "embedded":
        res["tracking_loop"] = _tracking_loop(prof, perc, args.seconds)
        res.update(_legacy_refeed(prof, frame, mask_box, res["batch2_masked_refeed"], args.seconds))
    res["detections_batch1"] = len(last["d"])
    res["detections_batch2"] = len(last["d2"])
    if hasattr(perc, "detector"):
        res.update(_detector_parts(perc.detector, img, mask_box, args.seconds, embedded=name == "embedded"))
    res["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    return res


def _build_backend(name: str, prof, threads: int, res: dict):
    """The perception stage named by ``--backends`` (weights made here: random FastSAM, an exported
    ONNX), its build facts added to ``res``."""
    from companion.perception import build_perception
    from companion.perception.base import DetectorPerception

    p = prof.perception
    if name == "embedded":
        perc = build_perception(prof.with_overrides({"perception.backend": "embedded"}))
        res["feature_input_wh"] = list(perc.detector.feature_input_wh)
        res["proposal_long_side_px"] = perc.detector.proposal_long_side_px
        res["backbone_runtime"] = perc.detector.backbone_runtime
        return perc
    if name.startswith("fastsam-"):
        from companion.perception.fastsam import FastSamDetector

        det = FastSamDetector.random(name[-1], input_wh=(p.input_width_px, p.input_height_px),
                                     score_threshold=p.score_threshold, iou_threshold=p.nms_iou_threshold,
                                     max_detections=p.max_detections)
        res["input_wh"] = list(det.input_wh)
        return DetectorPerception(det, p.max_detections, True)
    if name.startswith("onnx-"):
        det = _exported_onnx(name, p, threads)
        res["providers"] = det.providers
        res["input_wh"] = list(det.input_wh)
        return DetectorPerception(det, p.max_detections, True)
    raise SystemExit(f"unknown backend {name!r}")


def _exported_onnx(name: str, p, threads: int):
    """A random YOLOv8-seg exported by tools/export_detector.py into a temporary folder, loaded."""
    import importlib.util
    from pathlib import Path

    import torch

    from companion.perception.onnx_backend import OnnxDetector
    from companion.perception.yolov8 import YoloV8Seg

    tool = Path(__file__).resolve().parents[2] / "tools" / "export_detector.py"
    spec = importlib.util.spec_from_file_location("export_detector", tool)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tmp = tempfile.mkdtemp(prefix="bench-onnx-")
    torch.manual_seed(0)
    rep = mod.export(YoloV8Seg(name[-1], 1), Path(tmp), name, (p.input_width_px, p.input_height_px))
    return OnnxDetector(rep["onnx"], device=p.device, score_threshold=p.score_threshold,
                        iou_threshold=p.nms_iou_threshold, max_detections=p.max_detections, threads=threads)


def _legacy_refeed(prof, frame, mask_box, batch2: dict, seconds: float) -> dict:
    """Side by side in the same process: the pre-tracking-path re-feed (the whole masked frame
    stacked with the live one, full-frame proposals on every frame); tools/bench_embedded_tracking.py
    interleaves the two for steadier ratios."""
    from companion.perception import build_perception

    p = prof.perception
    out = {"tracking_path": {k: getattr(p, k) for k in ("masked_crop", "masked_crop_margin_px", "full_search_every",
                                                         "live_region")}}
    legacy = build_perception(prof.with_overrides({"perception.backend": "embedded", "perception.masked_crop": False,
                                                   "perception.full_search_every": 1, "perception.live_region": False}))
    out["legacy_batch2_whole_masked_frame"] = _time(lambda: legacy.process(frame, mask_box), seconds)
    out["batch2_over_legacy_median"] = round(batch2["median_ms"] / out["legacy_batch2_whole_masked_frame"]["median_ms"], 3)
    legacy.detector.close()
    return out


def _detector_parts(det, img, mask_box, seconds: float, *, embedded: bool) -> dict:
    """The detector's parts timed alone: feature sampling at 30 / 300 boxes, and (embedded) the
    proposals and the backbone."""
    import numpy as np

    from companion.perception.base import box_centres, features_at

    out: dict = {}
    raws = det.detect([img])
    fm = raws[0].maps
    out["feature_dim"] = fm.dim
    pts = box_centres(np.asarray(raws[0].boxes_xywh_px).reshape(-1, 4))
    pts = np.resize(pts, (300, 2)) if len(pts) else np.zeros((300, 2), np.float32) + 100
    out["features_at_30_boxes"] = _time(lambda: features_at(fm, pts[:30]), min(seconds, 1.0))
    out["features_at_300_boxes"] = _time(lambda: features_at(fm, pts), min(seconds, 1.0))
    if embedded:
        crop, origin = det.masked_crop_of(det._small(img), mask_box, (img.shape[1], img.shape[0]))
        out["masked_crop_wh"] = [int(crop.shape[1]), int(crop.shape[0])]
        t = min(seconds, 2.0)
        out["embedded_parts"] = {
            "proposals_full_frame": _time(lambda: det._propose(img, None), t),
            "proposals_gated_with_window": _time(lambda: det._propose(img, mask_box), t),
            "proposals_gate_region_with_window": _time(lambda: det._propose(img, mask_box, False), t),
            "backbone_masked_crop": _time(lambda: det._forward(crop[None], det.crop_replicate_sides(crop, origin)), t),
            "backbone_batch1": _time(lambda: det.maps_for([img]), t),
            "backbone_batch2": _time(lambda: det.maps_for([img, img]), t),
        }
    return out



def run(args: argparse.Namespace) -> int:
    if args.one:
        print(json.dumps(_one(args.one, args)))
        return 0
    out = {"command": "companion bench " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "companion bench",
           "machine": machine(), "seconds": args.seconds, "profile": args.profile, "results": []}
    env = dict(os.environ)
    for name in args.backends:
        cmd = [sys.executable, "-m", "companion", "bench", "--one", name, "--seconds", str(args.seconds),
               "--profile", args.profile, "--threads", str(args.threads)]
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if r.returncode != 0:
            out["results"].append({"backend": name, "error": (r.stderr or r.stdout)[-2000:]})
            continue
        res = json.loads(r.stdout.strip().splitlines()[-1])
        out["results"].append(res)
        print(f"bench: {name}: batch1 {res['batch1_no_mask']['median_ms']} ms, batch2 (masked re-feed) "
              f"{res['batch2_masked_refeed']['median_ms']} ms, peak RSS {res['peak_rss_mb']} MB", file=sys.stderr)
        if "tracking_loop" in res:
            tl = res["tracking_loop"]
            print(f"bench: {name}: tracking path (detector + tracker, {tl['sequence']}): median {tl['median_ms']} ms "
                  f"= {tl['fps_median']} frames/s; stages {tl['stages_median_ms']['all_frames']}", file=sys.stderr)
    out["loadavg_end"] = list(os.getloadavg())
    text = json.dumps(out, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)
    return 0 if all("error" not in r for r in out["results"]) else 1
