"""Weight-free class-agnostic object proposals (OpenCV): MSER regions + Canny contour boxes.

Measured choice (system.md): MSER on gray with delta 1 and max_area raised to 1/4 of the frame,
plus bounding boxes of external contours of Canny edge maps at three thresholds, computed at a
reduced long side (480 px).  No NMS: it throws away the right box when scores are weak.
When a prior box (the previous / mask box) is given, proposals are gated to it (centre within
3 box sizes, area 1/4..4x) and a native-resolution search of a window around it is added
(:meth:`ProposalGenerator.propose`); :meth:`ProposalGenerator.propose_prioritised` returns those
first, followed by the rest of the frame's proposals, so a capped list still allows a global search.
With ``full=False`` (the tracking path between full-frame searches) the frame-scale search runs only
on the gate's region (``REGION_FACTOR`` prior sizes around it, same scale as the full frame), which
gives the same gated boxes for a small target at a fraction of the cost; boxes of that region outside
the gate follow as non-priority ones.

Boxes are (x, y, w, h) float32 in pixels of the image passed in.  Scores in [0, 1] are an
objectness cue, measured on the five real sequences as a ranking (share of frames whose top-300
proposals still hold an IoU >= 0.5 box): colour contrast between the box and a ring around it
(CIE Lab distance of the means; 0.78) times how well edges outline the box (0.41 alone: it
favours tiny boxes; random ranking 0.65; all proposals 0.89).
"""

from __future__ import annotations

import cv2
import numpy as np

CANNY_THRESHOLDS = ((50, 150), (100, 200), (25, 75))
GATE_CENTRE_FACTOR = 3.0
GATE_AREA_RATIO = 4.0
WINDOW_FACTOR = 4.0  # the native window is this many prior-box sizes wide and high
WINDOW_MAX_SIDE_PX = 480  # a larger window is downscaled to this long side (cost bound)
MIN_SIDE_PX = 2.0
# the region searched at frame scale when full=False: the gate (centre within 3 sizes) plus room for
# a box of up to 2x the prior's side centred on the gate's edge -> +-5 sizes around the prior's centre
REGION_FACTOR = 2 * (GATE_CENTRE_FACTOR + 2.0)


class ProposalGenerator:
    """MSER + Canny proposals; one instance per thread (cv2.MSER objects are not shared)."""

    def __init__(self, long_side_px: int = 480, window_factor: float = WINDOW_FACTOR):
        self.long_side_px = int(long_side_px)
        self.window_factor = float(window_factor)
        self._mser = cv2.MSER_create(delta=1, min_area=30, max_area=14400)

    # --- one image, one scale -------------------------------------------------------------
    def _raw(self, gray: np.ndarray, extra=()) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (x, y, w, h) in ``gray``'s pixels (float32, sorted, unique) and the dilated union
        edge map; ``extra``: more single-channel images (same size) whose MSER regions join the boxes."""
        h, w = gray.shape
        self._mser.setMaxArea(max(int(h * w / 4), 60))
        boxes = [np.asarray(self._mser.detectRegions(ch)[1], np.int32).reshape(-1, 4) for ch in (gray, *extra)]
        # the three Canny maps share one Sobel pair (what cv2.Canny(gray) computes each time: equal maps)
        dx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
        dy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
        edges_all = None
        for lo, hi in CANNY_THRESHOLDS:
            e = cv2.Canny(dx, dy, lo, hi)
            edges_all = e if edges_all is None else cv2.bitwise_or(edges_all, e)
            cs, _ = cv2.findContours(e, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            if cs:
                boxes.append(_bounding_rects(cs))
        b = np.concatenate(boxes, axis=0)
        b = b[(b[:, 2] >= MIN_SIDE_PX) & (b[:, 3] >= MIN_SIDE_PX)]
        edges = cv2.dilate(edges_all, np.ones((3, 3), np.uint8))
        return _unique_rows(b).astype(np.float32), edges

    @staticmethod
    def _contrast(boxes: np.ndarray, bgr_small: np.ndarray) -> np.ndarray:
        """Lab distance between the mean colour inside each box and in a ring 25 % of its size around it."""
        lab = cv2.cvtColor(bgr_small, cv2.COLOR_BGR2LAB)
        ii = cv2.integral(lab, sdepth=cv2.CV_64F)  # from uint8: the same (exact) sums as from float
        H, W = lab.shape[:2]

        def rect(x0, y0, x1, y1):
            x0 = np.clip(np.round(x0), 0, W).astype(int); x1 = np.clip(np.round(x1), 0, W).astype(int)
            y0 = np.clip(np.round(y0), 0, H).astype(int); y1 = np.clip(np.round(y1), 0, H).astype(int)
            return ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0], np.maximum((x1 - x0) * (y1 - y0), 0)[:, None]

        x0, y0, bw, bh = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
        si, ai = rect(x0, y0, x0 + bw, y0 + bh)
        so, ao = rect(x0 - 0.25 * bw, y0 - 0.25 * bh, x0 + 1.25 * bw, y0 + 1.25 * bh)
        inner = si / np.maximum(ai, 1)
        ring = (so - si) / np.maximum(ao - ai, 1)
        d = np.linalg.norm(inner - ring, axis=1)
        return np.where((ao - ai)[:, 0] > 0, d, 0.0)

    @staticmethod
    def _ring_scores(boxes: np.ndarray, edges: np.ndarray) -> np.ndarray:
        """Share of edge pixels in a 2-px ring just inside each box's border (integral image)."""
        if len(boxes) == 0:
            return np.zeros((0,), np.float32)
        ii = cv2.integral((edges > 0).astype(np.uint8), sdepth=cv2.CV_32S).astype(np.float64)
        H, W = edges.shape

        def rect_sum(x0, y0, x1, y1):
            x0 = np.clip(x0, 0, W).astype(int); x1 = np.clip(x1, 0, W).astype(int)
            y0 = np.clip(y0, 0, H).astype(int); y1 = np.clip(y1, 0, H).astype(int)
            return ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0], np.maximum((x1 - x0) * (y1 - y0), 0)

        x0, y0 = np.round(boxes[:, 0]), np.round(boxes[:, 1])
        x1, y1 = x0 + np.round(boxes[:, 2]), y0 + np.round(boxes[:, 3])
        so, ao = rect_sum(x0, y0, x1, y1)
        si, ai = rect_sum(x0 + 2, y0 + 2, x1 - 2, y1 - 2)
        si = np.where((x1 - x0 > 4) & (y1 - y0 > 4), si, 0.0)
        ai = np.where((x1 - x0 > 4) & (y1 - y0 > 4), ai, 0)
        ring = np.maximum(ao - ai, 1)
        return np.clip((so - si) / ring, 0.0, 1.0).astype(np.float32)

    def _at_scale(self, bgr: np.ndarray, long_side: int, scale: float | None = None,
                  colour: bool = False, scored: bool = True) -> tuple[np.ndarray, np.ndarray]:
        h, w = bgr.shape[:2]
        if min(h, w) < 8:  # MSER needs a few pixels; nothing to propose in a sliver
            return np.zeros((0, 4), np.float32), np.zeros((0,), np.float32)
        s = min(1.0, long_side / max(h, w)) if scale is None else min(1.0, float(scale))
        small = bgr
        if s < 1.0:
            small = cv2.resize(bgr, (max(int(round(w * s)), 8), max(int(round(h * s)), 8)), interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)
        sx, sy = gray.shape[1] / w, gray.shape[0] / h
        extra = ()
        if colour:  # the opponent channels: a target of the ground's brightness but not its colour
            lab = cv2.cvtColor(small, cv2.COLOR_BGR2LAB)
            extra = (np.ascontiguousarray(lab[:, :, 1]), np.ascontiguousarray(lab[:, :, 2]))
        b, edges = self._raw(gray, extra)
        if len(b) and scored:
            contrast = 1.0 - np.exp(-self._contrast(b, small) / 30.0)
            scores = (contrast * (0.5 + 0.5 * self._ring_scores(b, edges))).astype(np.float32)
        else:
            scores = np.zeros((len(b),), np.float32)
        b = b.copy()
        b[:, [0, 2]] /= sx
        b[:, [1, 3]] /= sy
        return b, scores

    # --- public ---------------------------------------------------------------------------
    def propose(self, bgr: np.ndarray, prior_box_xywh: np.ndarray | None = None,
                full: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(boxes (N, 4) float32, scores (N,) float32) in pixels of ``bgr``; with a prior, the gated
        ones (``full=False``: searched in the gate's region only, see :meth:`propose_prioritised`)."""
        if prior_box_xywh is None:
            return self._at_scale(bgr, self.long_side_px)
        prior = np.asarray(prior_box_xywh, np.float32).reshape(4)
        boxes, scores = self._at_scale(bgr, self.long_side_px) if full else self._region(bgr, prior)
        parts_b, parts_s = [boxes], [scores]
        if self.window_factor > 0:
            wb, ws = self._window(bgr, prior)
            parts_b.append(wb)
            parts_s.append(ws)
        boxes = np.concatenate(parts_b)
        scores = np.concatenate(parts_s)
        keep = gate(boxes, prior)
        return boxes[keep], scores[keep]

    def propose_prioritised(self, bgr: np.ndarray, prior_box_xywh: np.ndarray | None = None, full: bool = True):
        """(boxes, scores, priority): with a prior, the gated + window proposals first (priority True),
        then every other full-frame proposal (False); without one, all proposals, priority False.
        ``full=False`` (only with a prior): the frame-scale search covers the gate's region only, the
        non-priority rest is that region's proposals outside the gate."""
        if prior_box_xywh is None:
            boxes, scores = self._at_scale(bgr, self.long_side_px)
            return boxes, scores, np.zeros(len(boxes), bool)
        prior = np.asarray(prior_box_xywh, np.float32).reshape(4)
        if full:
            boxes, scores = self._at_scale(bgr, self.long_side_px)
        else:
            boxes, scores = self._region(bgr, prior)
        g = gate(boxes, prior)
        pb, ps = [boxes[g]], [scores[g]]
        if self.window_factor > 0:
            wb, ws = self._window(bgr, prior)
            wg = gate(wb, prior)
            pb.append(wb[wg])
            ps.append(ws[wg])
        pb, ps = np.concatenate(pb), np.concatenate(ps)
        out_b = np.concatenate([pb, boxes[~g]])
        out_s = np.concatenate([ps, scores[~g]])
        pri = np.zeros(len(out_b), bool)
        pri[: len(pb)] = True
        return out_b, out_s, pri

    def _region(self, bgr: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frame-scale proposals of the gate's region only (the full frame's scale, not the region's)."""
        H, W = bgr.shape[:2]
        s = min(1.0, self.long_side_px / max(H, W))
        cx, cy = prior[0] + prior[2] / 2, prior[1] + prior[3] / 2
        hw, hh = REGION_FACTOR * max(prior[2], 1.0) / 2, REGION_FACTOR * max(prior[3], 1.0) / 2
        x0, y0 = int(max(0, np.floor(cx - hw))), int(max(0, np.floor(cy - hh)))
        x1, y1 = int(min(W, np.ceil(cx + hw))), int(min(H, np.ceil(cy + hh)))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return np.zeros((0, 4), np.float32), np.zeros((0,), np.float32)
        b, sc = self._at_scale(bgr[y0:y1, x0:x1], self.long_side_px, scale=s)
        b[:, 0] += x0
        b[:, 1] += y0
        return b, sc

    def _window(self, bgr: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H, W = bgr.shape[:2]
        cx, cy = prior[0] + prior[2] / 2, prior[1] + prior[3] / 2
        hw, hh = self.window_factor * prior[2] / 2, self.window_factor * prior[3] / 2
        x0, y0 = int(max(0, np.floor(cx - hw))), int(max(0, np.floor(cy - hh)))
        x1, y1 = int(min(W, np.ceil(cx + hw))), int(min(H, np.ceil(cy + hh)))
        return self._window_rect(bgr, (x0, y0, x1, y1), WINDOW_MAX_SIDE_PX)

    def _window_rect(self, bgr: np.ndarray, rect, max_side: int, colour: bool = False,
                     scored: bool = True) -> tuple[np.ndarray, np.ndarray]:
        x0, y0, x1, y1 = (int(v) for v in rect)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return np.zeros((0, 4), np.float32), np.zeros((0,), np.float32)
        b, s = self._at_scale(bgr[y0:y1, x0:x1], max_side, colour=colour, scored=scored)
        b[:, 0] += x0
        b[:, 1] += y0
        return b, s

    def propose_window(self, bgr: np.ndarray, rect_xyxy, max_side_px: int = WINDOW_MAX_SIDE_PX,
                       colour: bool = False) -> np.ndarray:
        """Boxes (N, 4) float32 in frame pixels of the window ``(x0, y0, x1, y1)`` (integers, inside
        ``bgr``), searched at native resolution up to a long side of ``max_side_px``; ``colour``:
        MSER also on the CIE Lab a and b channels.  Unscored (the caller ranks them)."""
        return self._window_rect(bgr, rect_xyxy, max_side_px, colour, scored=False)[0]


def _bounding_rects(contours) -> np.ndarray:
    """(N, 4) int32 ``cv2.boundingRect`` of each contour, in one pass over all their points."""
    n = np.fromiter((len(c) for c in contours), np.intp, len(contours))
    pts = np.concatenate(contours).reshape(-1, 2)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    lo, hi = np.minimum.reduceat(pts, start), np.maximum.reduceat(pts, start)
    return np.concatenate([lo, hi - lo + 1], axis=1).astype(np.int32)


def _unique_rows(b: np.ndarray) -> np.ndarray:
    """``np.unique(b, axis=0)`` for non-negative int32 boxes below 2**15 (the same sorted rows),
    through one int64 key per row instead of a lexicographic sort of rows."""
    if not len(b):
        return b.reshape(0, 4)
    k = b.astype(np.int64)
    if k.min() < 0 or k.max() >= 1 << 15:
        return np.unique(b, axis=0)
    key = np.unique(((k[:, 0] << 45) | (k[:, 1] << 30) | (k[:, 2] << 15) | k[:, 3]))
    m = (1 << 15) - 1
    return np.stack([key >> 45, (key >> 30) & m, (key >> 15) & m, key & m], axis=1).astype(np.int32)


def gate(boxes: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """Boolean mask: centre within GATE_CENTRE_FACTOR prior sizes, area within 1/4..4x of the prior's."""
    pw, ph = max(float(prior[2]), 1.0), max(float(prior[3]), 1.0)
    pcx, pcy = prior[0] + pw / 2, prior[1] + ph / 2
    cx, cy = boxes[:, 0] + boxes[:, 2] / 2, boxes[:, 1] + boxes[:, 3] / 2
    area = boxes[:, 2] * boxes[:, 3]
    pa = pw * ph
    return ((np.abs(cx - pcx) <= GATE_CENTRE_FACTOR * pw) & (np.abs(cy - pcy) <= GATE_CENTRE_FACTOR * ph)
            & (area >= pa / GATE_AREA_RATIO) & (area <= pa * GATE_AREA_RATIO))


def iou_xywh(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) -> (N, M) IoU of x, y, w, h boxes."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    ax1, ay1 = a[:, 0] + a[:, 2], a[:, 1] + a[:, 3]
    bx1, by1 = b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    iw = np.clip(np.minimum(ax1[:, None], bx1[None]) - np.maximum(a[:, 0][:, None], b[:, 0][None]), 0, None)
    ih = np.clip(np.minimum(ay1[:, None], by1[None]) - np.maximum(a[:, 1][:, None], b[:, 1][None]), 0, None)
    inter = iw * ih
    union = (a[:, 2] * a[:, 3])[:, None] + (b[:, 2] * b[:, 3])[None] - inter
    return inter / np.maximum(union, 1e-9)
