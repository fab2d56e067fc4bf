"""``companion eval --render``: one annotated video per sequence (annotation green, trackers in
their own colours, a failure drawn as a cross at its last corner), to look at failures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from companion.eval.datasets import Sequence

COLOURS = [(0, 0, 255), (255, 0, 0), (0, 200, 255), (255, 0, 255), (255, 255, 0), (0, 128, 255),
           (128, 0, 255), (200, 200, 200), (0, 255, 128), (128, 128, 0)]


def render_sequence(seq: Sequence, per_tracker: dict[str, dict], path: Path, fps: float = 10.0) -> Path:
    first = seq.image(0)
    h, w = first.shape[:2]
    scale = min(1.0, 960.0 / max(w, h))
    size = (int(w * scale), int(h * scale))
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not vw.isOpened():
        raise IOError(f"cannot open a video writer for {path}")
    names = list(per_tracker)
    try:
        for i in range(len(seq)):
            img = seq.image(i) if i else first
            img = cv2.resize(img, size) if scale != 1.0 else img.copy()
            g = seq.gt_xywh[i]
            if np.all(np.isfinite(g)):
                p = (g * scale).astype(int)
                cv2.rectangle(img, (p[0], p[1]), (p[0] + p[2], p[1] + p[3]), (0, 255, 0), 2)
            for k, name in enumerate(names):
                m = per_tracker[name]
                b = np.asarray(m["boxes"][i], float) * scale
                col = COLOURS[k % len(COLOURS)]
                if m["failed"][i]:
                    x, y = int(b[0]), int(b[1])
                    cv2.drawMarker(img, (x, y), col, cv2.MARKER_TILTED_CROSS, 12, 2)
                else:
                    cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[0] + b[2]), int(b[1] + b[3])), col, 1)
                cv2.putText(img, name, (8, 18 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, col, 1, cv2.LINE_AA)
            cv2.putText(img, f"{seq.name} {i + 1}/{len(seq)}", (8, size[1] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 255, 0), 1, cv2.LINE_AA)
            vw.write(img)
    finally:
        vw.release()
    return path
