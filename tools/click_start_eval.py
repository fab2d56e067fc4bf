"""How well does a click start on the object under it?  (issue 13, item 2)

For every ``--every``-th annotated frame of each sequence, the frame's detections (the profile's
perception, no prior: a full search, as at a start) and a click at the annotated box's centre go to

* ``old``: the rule before issue 13 (the valid detection whose centre is nearest the click), and
* ``new``: :func:`companion.tracking.click.click_start`,

and the start box is compared with the annotation: mean IoU, share with IoU >= 0.5, share that
contains the click, per sequence and as the mean over sequences (and over the two halves of the
sorted sequence list, A = 1st, 3rd, ... and B = 2nd, 4th, ...: choose on one, report on the other).

``--synthetic N``: tiny far targets (8x8, 11x8 and 21x12 px: a car at 100 m from a drone) --
the central 60 % of each sequence's first annotated box, resized to that size, pasted N times at random places of
another 1280x720 sequence's frame (seeded), clicked at its centre.

    PYTHONPATH=. python tools/click_start_eval.py --dataset ../shared/data/sot --every 5 --synthetic 8 --out click.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion.config import load_profile  # noqa: E402
from companion.eval.datasets import find_sequences  # noqa: E402
from companion.messages import Frame  # noqa: E402
from companion.perception import build_perception  # noqa: E402
from companion.perception.proposals import iou_xywh  # noqa: E402
from companion.tracking.click import click_start  # noqa: E402

TINY_SIZES_WH = ((8, 8), (11, 8), (21, 12))


def nearest_centre(dets, x: float, y: float):
    """The start before issue 13 (``Tracker.select_point``): the nearest valid detection centre."""
    b = np.asarray(dets.boxes_xywh_px, np.float64).reshape(-1, 4)
    ok = np.all(np.isfinite(b), axis=1) & (b[:, 2] > 0) & (b[:, 3] > 0)
    if not ok.any():
        return None
    c = b[:, :2] + b[:, 2:] / 2
    return b[int(np.argmin(np.where(ok, np.hypot(c[:, 0] - x, c[:, 1] - y), np.inf)))]


def _score(box, truth, x, y) -> tuple[float, bool]:
    if box is None:
        return 0.0, False
    b = np.asarray(box, float)
    inside = bool(b[0] <= x <= b[0] + b[2] and b[1] <= y <= b[1] + b[3])
    return float(iou_xywh(b[None], np.asarray(truth, float)[None])[0, 0]), inside


class Tally:
    def __init__(self):
        self.rows: dict[str, list] = {"old": [], "new": []}
        self.reasons: dict[str, int] = {}
        self.t_new = 0.0

    def add(self, image, dets, truth):
        x, y = truth[0] + truth[2] / 2, truth[1] + truth[3] / 2
        self.rows["old"].append(_score(nearest_centre(dets, x, y), truth, x, y))
        t0 = time.perf_counter()
        st = click_start(image, dets, x, y)
        self.t_new += time.perf_counter() - t0
        self.rows["new"].append(_score(st.box_xywh_px, truth, x, y))
        self.reasons[st.reason] = self.reasons.get(st.reason, 0) + 1

    def summary(self) -> dict:
        out = {"frames": len(self.rows["new"]), "reasons": self.reasons,
               "new_ms": 1000 * self.t_new / max(len(self.rows["new"]), 1)}
        for k, r in self.rows.items():
            a = np.asarray(r, float).reshape(-1, 2)
            out[k] = {"mean_iou": float(a[:, 0].mean()) if len(a) else 0.0,
                      "iou_ge_0.5": float((a[:, 0] >= 0.5).mean()) if len(a) else 0.0,
                      "contains_click": float(a[:, 1].mean()) if len(a) else 0.0}
        return out


def _mean(per: dict, names: list[str]) -> dict:
    out = {}
    for k in ("old", "new"):
        out[k] = {m: float(np.mean([per[n][k][m] for n in names])) for m in ("mean_iou", "iou_ge_0.5", "contains_click")}
    return out


def _table(title: str, per: dict, means: dict) -> list[str]:
    lines = [f"## {title}", "", "| sequence | frames | old IoU | new IoU | old IoU>=.5 | new IoU>=.5 | old contains | new contains |",
             "|---|---|---|---|---|---|---|---|"]
    for n, r in list(per.items()) + list(means.items()):
        o, w = r["old"], r["new"]
        lines.append(f"| {n} | {r.get('frames', '')} | {o['mean_iou']:.3f} | {w['mean_iou']:.3f} | {o['iou_ge_0.5']:.2f} | "
                     f"{w['iou_ge_0.5']:.2f} | {o['contains_click']:.2f} | {w['contains_click']:.2f} |")
    return lines + [""]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", default=str(ROOT.parent / "shared" / "data" / "sot"))
    p.add_argument("--profile", default="indoor", help="profile whose perception gives the detections")
    p.add_argument("--every", type=int, default=5, metavar="K", help="every K-th annotated frame")
    p.add_argument("--sequences", help="comma-separated subset")
    p.add_argument("--synthetic", type=int, default=0, metavar="N", help="tiny pasted targets per size and sequence")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="write the numbers as JSON here")
    a = p.parse_args(argv)
    perception = build_perception(load_profile(a.profile))
    seqs = find_sequences(a.dataset, a.sequences.split(",") if a.sequences else None)
    if not seqs:
        print(f"no sequences under {a.dataset}", file=sys.stderr)
        return 2
    per: dict[str, dict] = {}
    for s in seqs:
        tally = Tally()
        for i in range(0, len(s), max(a.every, 1)):
            g = s.gt_xywh[i]
            if not np.all(np.isfinite(g)):
                continue
            img = s.image(i)
            tally.add(img, perception.process(Frame(t_s=i / s.fps, seq=i, image_bgr=img)), g)
        per[s.name] = tally.summary()
        r = per[s.name]
        print(f"{s.name:12s} {r['frames']:4d} frames  IoU old {r['old']['mean_iou']:.3f} new {r['new']['mean_iou']:.3f}  "
              f"contains old {r['old']['contains_click']:.2f} new {r['new']['contains_click']:.2f}  "
              f"{r['new_ms']:.0f} ms  {r['reasons']}", file=sys.stderr, flush=True)
    names = sorted(per)
    means = {"mean (all)": _mean(per, names), "mean A (1st, 3rd..)": _mean(per, names[0::2]),
             "mean B (2nd, 4th..)": _mean(per, names[1::2])}
    lines = ["# click start: old (nearest centre) vs new (companion.tracking.click)", "",
             f"dataset {a.dataset}, every {a.every}th annotated frame, click at the annotated centre, profile {a.profile}", ""]
    lines += _table("real sequences", per, means)
    result = {"sequences": per, "means": means}
    if a.synthetic > 0:
        result["synthetic"] = synthetic(perception, seqs, a.synthetic, a.seed)
        lines += _table("synthetic tiny targets (a real object resized, pasted on another sequence's frame)",
                        result["synthetic"], {})
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=1))
    return 0


def synthetic(perception, seqs, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    objects = []
    for s in seqs:
        g = s.gt_xywh[0]
        if np.all(np.isfinite(g)):
            img = s.image(0)
            # the central 60 % of the annotated box: the object's own pixels, little of its background
            x0, y0 = int(max(0, g[0] + 0.2 * g[2])), int(max(0, g[1] + 0.2 * g[3]))
            objects.append(img[y0:int(g[1] + 0.8 * g[3]), x0:int(g[0] + 0.8 * g[2])].copy())
    backs = [s for s in seqs if s.image(0).shape[:2] == (720, 1280)]
    out = {}
    for w, h in TINY_SIZES_WH:
        tally = Tally()
        for bi, s in enumerate(backs):
            frame = s.image(len(s) // 2)
            for k in range(n):
                obj = cv2.resize(objects[(bi + k + 1) % len(objects)], (w, h), interpolation=cv2.INTER_AREA)
                img = frame.copy()
                x = int(rng.integers(8, 1280 - w - 8))
                y = int(rng.integers(8, 720 - h - 8))
                img[y:y + h, x:x + w] = obj
                tally.add(img, perception.process(Frame(t_s=0.0, seq=k, image_bgr=img)), np.array([x, y, w, h], float))
        out[f"{w}x{h}"] = tally.summary()
        r = out[f"{w}x{h}"]
        print(f"synthetic {w}x{h}: IoU old {r['old']['mean_iou']:.3f} new {r['new']['mean_iou']:.3f} "
              f"contains new {r['new']['contains_click']:.2f} {r['reasons']}", file=sys.stderr, flush=True)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
