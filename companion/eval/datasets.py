"""Annotated single-object sequences on disk.

Layouts understood (``find_sequences``):

* OTB: ``<root>/<seq>/img/*.jpg`` + ``<root>/<seq>/groundtruth_rect.txt`` (also a single sequence
  folder given directly);
* UAV123: ``<root>/data_seq/UAV123/<seq>/*.jpg`` + ``<root>/anno/UAV123/<seq>.txt`` (also
  ``UAV123_10fps``; a root that is the ``UAV123`` folder itself works too).

Annotations are ``x,y,w,h`` per line (comma, tab or space separated), top-left corner + size in
1-based pixels (OTB / UAV123 / DTB70 toolkits); :func:`load_groundtruth` returns 0-based boxes.
Rows with NaN (UAV123 marks the target out of view that way) stay NaN.  Line i belongs to the
i-th image in sorted order; extra images beyond the annotation are ignored.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_EXT = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass
class Sequence:
    name: str
    frames: list[Path]
    gt_xywh: np.ndarray  # (N, 4) float, 0-based pixels; NaN rows = no annotation
    fps: float = 30.0

    def __len__(self) -> int:
        return len(self.frames)

    def image(self, i: int) -> np.ndarray:
        img = cv2.imread(str(self.frames[i]), cv2.IMREAD_COLOR)
        if img is None:
            raise IOError(f"cannot read image {self.frames[i]}")
        return img

    def truncated(self, n: int | None) -> "Sequence":
        if not n or n >= len(self):
            return self
        return Sequence(self.name, self.frames[:n], self.gt_xywh[:n], self.fps)

    def starts(self, k: int) -> list["Sequence"]:
        """OTB's temporal robustness evaluation (TRE, Wu et al. 2013, with ``k`` segments instead of
        20): the sequence from ``k`` start frames, the i-th the first annotated frame (finite, positive
        size: a tracker starts on it) at or after ``i * len / k``, each to the end and named
        ``NAME@FRAME`` (``@0`` is the whole sequence).  One start per sequence (``k = 1``) is the
        usual one-pass evaluation; several make a per-sequence result that a chaotic event (one
        re-detection going one way or the other) cannot swing alone."""
        if k < 1:
            raise ValueError(f"starts: expected k >= 1, not {k}")
        g = self.gt_xywh
        ok = np.isfinite(g).all(axis=1) & (g[:, 2] > 0) & (g[:, 3] > 0)
        out, seen = [], set()
        for i in range(k):
            lo = int(i * len(self) / k)
            idx = np.flatnonzero(ok[lo:])
            if not len(idx):
                continue
            f = lo + int(idx[0])
            if f in seen or len(self) - f < 2:
                continue
            seen.add(f)
            out.append(Sequence(f"{self.name}@{f}", self.frames[f:], g[f:], self.fps))
        return out


def load_groundtruth(path: Path) -> np.ndarray:
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        parts = [p for p in re.split(r"[,\s]+", line) if p]
        if len(parts) < 4:
            raise ValueError(f"{path}: bad annotation line {line!r}")
        rows.append([float(p) if p.lower() != "nan" else np.nan for p in parts[:4]])
    gt = np.asarray(rows, dtype=float).reshape(-1, 4)
    gt[:, :2] -= 1.0  # 1-based -> 0-based
    return gt


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT)


def _make(name: str, images: list[Path], gt_path: Path, fps: float) -> Sequence | None:
    if not images or not gt_path.is_file():
        return None
    gt = load_groundtruth(gt_path)
    n = min(len(images), len(gt))
    if n == 0:
        return None
    return Sequence(name, images[:n], gt[:n], fps)


def find_sequences(root: str | Path, names: list[str] | None = None) -> list[Sequence]:
    """All sequences under ``root`` (sorted by name), optionally only ``names``."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder not found: {root}")
    seqs: list[Sequence] = []
    # OTB: the root itself or its sub-folders.
    for d in [root, *sorted(p for p in root.iterdir() if p.is_dir())]:
        if (d / "img").is_dir() and (d / "groundtruth_rect.txt").is_file():
            s = _make(d.name, _images(d / "img"), d / "groundtruth_rect.txt", 30.0)
            if s:
                seqs.append(s)
    # UAV123.
    for data_dir, anno_dir in _uav_pairs(root):
        for d in sorted(p for p in data_dir.iterdir() if p.is_dir()):
            s = _make(d.name, _images(d), anno_dir / f"{d.name}.txt", 10.0 if "10fps" in str(data_dir) else 30.0)
            if s:
                seqs.append(s)
    seqs.sort(key=lambda s: s.name)
    if names:
        want = set(names)
        seqs = [s for s in seqs if s.name in want]
    return seqs


def _uav_pairs(root: Path):
    for sub in ("UAV123", "UAV123_10fps", "UAV20L"):
        if (root / "data_seq" / sub).is_dir() and (root / "anno" / sub).is_dir():
            yield root / "data_seq" / sub, root / "anno" / sub
    if root.name.startswith("UAV") and (root.parent.parent / "anno" / root.name).is_dir():
        yield root, root.parent.parent / "anno" / root.name
