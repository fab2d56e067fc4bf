"""Class-agnostic recall of a proposal source on annotated sequences (OTB-style folders).

A sequence folder holds ``img/`` (frames sorted by name) and ``groundtruth_rect.txt`` (one
``x,y,w,h`` line per frame, 1-based pixels; converted here to 0-based).  Recall@t = share of
frames where some proposal has IoU >= t with the annotated box.  "full" uses the whole frame;
"gated" passes the previous frame's annotated box as the prior (what the tracker provides).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from companion.perception.proposals import iou_xywh

ProposeFn = Callable[[np.ndarray, "np.ndarray | None"], np.ndarray]


def read_groundtruth(path: Path) -> np.ndarray:
    """(N, 4) 0-based x, y, w, h; rows with NaN / non-positive size are kept as NaN."""
    rows = []
    for line in Path(path).read_text().splitlines():
        if not line.strip():
            continue
        vals = [float(v) for v in re.split(r"[,\s\t]+", line.strip()) if v]
        rows.append(vals[:4] if len(vals) >= 4 else [np.nan] * 4)
    gt = np.asarray(rows, np.float64)
    gt[:, :2] -= 1.0
    bad = ~np.all(np.isfinite(gt), axis=1) | (gt[:, 2] <= 0) | (gt[:, 3] <= 0)
    gt[bad] = np.nan
    return gt


def sequence_recall(seq_dir: Path, propose: ProposeFn, every: int = 1, thresholds=(0.5, 0.7),
                    max_frames: int | None = None) -> dict:
    seq_dir = Path(seq_dir)
    frames = sorted((seq_dir / "img").iterdir())
    gt = read_groundtruth(seq_dir / "groundtruth_rect.txt")
    n = min(len(frames), len(gt))
    idx = [i for i in range(0, n, every) if np.all(np.isfinite(gt[i]))]
    if max_frames:
        idx = idx[:max_frames]
    hits = {m: {t: 0 for t in thresholds} for m in ("full", "gated")}
    counts = {"full": 0, "gated": 0}
    best = {"full": [], "gated": []}
    for i in idx:
        img = cv2.imread(str(frames[i]), cv2.IMREAD_COLOR)
        if img is None:
            continue
        for mode in ("full", "gated"):
            prior = gt[i - 1] if (mode == "gated" and i > 0 and np.all(np.isfinite(gt[i - 1]))) else None
            if mode == "gated" and prior is None:
                continue
            boxes = propose(img, prior)
            m = float(iou_xywh(gt[i][None], boxes).max()) if len(boxes) else 0.0
            best[mode].append(m)
            counts[mode] += 1
            if "n_props_" + mode not in hits:
                hits["n_props_" + mode] = []
            hits["n_props_" + mode].append(len(boxes))
            for t in thresholds:
                hits[mode][t] += m >= t
    out = {"sequence": seq_dir.name, "frames": counts["full"]}
    for mode in ("full", "gated"):
        c = max(counts[mode], 1)
        for t in thresholds:
            out[f"{mode}_recall@{t}"] = round(hits[mode][t] / c, 3)
        out[f"{mode}_best_iou_mean"] = round(float(np.mean(best[mode])) if best[mode] else 0.0, 3)
        out[f"{mode}_proposals_mean"] = round(float(np.mean(hits.get("n_props_" + mode, [0]))), 1)
    return out
