"""Start on whatever is clicked: ``click_start(image, detections, x, y) -> ClickStart(box, reason)``.

A click inside the image always gives a box that contains it (issue 13, item 2).  The frame's
proposals are found at a reduced scale (``proposal_long_side_px``), so a small target (a car at
100 m is 8x8 px in 1280x720) has none, and the proposal whose centre is nearest the click is often
a neighbour or the background.  Here:

1. **Candidates**: the frame's detections that contain the click, plus a native-resolution local
   search -- the same MSER + Canny proposal generator, with MSER also on the Lab a / b channels (a
   target of the ground's brightness but not its colour), on click-centred windows of
   ``WINDOW_SIDES_PX`` (24 to 768 px, each at native resolution up to 480 px).  A local box that
   touches an inner edge of its window is the window cutting a larger object, not an object: it is
   dropped (the larger windows see that object whole).
2. **Choice** (a product of three cues, no threshold): *support* -- an object is found again by
   the windows of several scales, by the colour and grey searches and by the frame's detections, a
   texture fragment or a chance edge group once (sum over the candidates of IoU^2: a soft count of
   near-duplicates); *centredness* -- an operator clicks on the middle of what they mean, so
   ``(1 - r)^2`` where ``r`` is the click's offset from the box centre in half-sides + 1 px (0 at
   the centre, 1 on the border); *contrast* -- the CIE Lab distance between the box's mean colour
   and a ring 25 % of its size around it, to the power 1/4 (a weak cue: it separates a tiny target
   from its ground, but alone it prefers high-contrast fragments).  The exponents were chosen on
   half of ``shared/data/sot`` (A: the 1st, 3rd, ... sequence by name) and the synthetic tiny
   targets, and reported on the other half (see the issue-13 closing note).
3. **The whole, not a part** (:func:`merge_parts`): the generator finds an object's parts more
   often than the object (a walker's trousers are one MSER region and one Canny contour, trousers
   plus shirt plus head are neither), so the choice is often a part.  Unions of the chosen box with
   the proposals beside the click that touch it are scored like any candidate, except that a
   union's support is the mean over its pixels of the support of the part that brought each in (at
   most the chosen box's; 0 where no part covers it), and that its contrast (and the chosen box's,
   against which the unions compete) is the colour *distribution*'s, not the mean colour's: the
   share of its pixels whose colours its ring lacks (total variation between the palette
   histograms of box and ring, the frame's colours as 24 k-means centres).  A whole gathers parts
   of different colours, whose mean can be the ground's (a jogger's white top over dark trousers
   averages to the kerb's grey: Jogging-1@102 started on a 22x61 trousers-and-torso union), while
   none of them is in its ring of ground.  Its centredness is its own (a click at a walker's centre
   is near the centre of the walker, not of his trousers).  The search
   is a beam over growth steps, not a greedy merge: the simulator's walker is five stacked bands,
   and the union of the clicked band with any one neighbour scores lower than the band while the
   whole figure scores higher.  No new threshold: the same score decides.
4. **Fallback** (no candidate contains the click): a centre-surround search over click-centred
   boxes of 4 px to the frame size (steps of 2^(1/3), aspects 1:2, 1:1, 2:1) scored by the same
   Lab contrast normalised by the ring's colour variance; the best box is the start.

Without an image only the detections are used (support x centredness); when none contains the
click the nearest-centre detection is taken (reason ``"nearest"``: the only case where the box
may miss the click).  Measured (``tools/click_start_eval.py``) on every 5th frame of the 11
sequences of ``shared/data/sot`` against the nearest-centre rule: see the issue-13 closing note.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.perception.proposals import ProposalGenerator, iou_xywh

WINDOW_SIDES_PX = (24, 48, 96, 192, 384, 768)
WINDOW_MAX_SIDE_PX = 480  # a larger window is searched at this long side (the tracking path's bound)
RING = 0.25  # contrast ring width, in box sizes (as the proposals' own objectness score)
FALLBACK_MIN_SIDE_PX = 4.0
FALLBACK_STEP = 2.0 ** (1.0 / 3.0)
FALLBACK_ASPECTS = (0.5, 1.0, 2.0)  # w / h
MAX_MERGES = 8  # a bound on the growth steps per click (cost)
MERGE_BEAM = 4  # the unions kept per growth step (cost)
# the frame's colours as this many k-means centres: the union contrast's histogram bins (12 put a
# dark-teal garment and dark foliage in one bin: the simulator's runner, seed 5, lost to its own
# shirt band because his trousers' colour filled his ring of trees)
PALETTE_COLOURS = 24
PALETTE_SAMPLES = 4096  # pixels (a regular grid) the palette is fitted on (cost)
PALETTE_ITERATIONS = 8  # Lloyd steps (cost)


@dataclass(frozen=True)
class ClickStart:
    """The start box (x, y, w, h px, None = no start), why it was chosen, and the index of the
    detection it is (-1 when it came from the local search or the fallback)."""

    box_xywh_px: np.ndarray | None
    reason: str  # "detection" | "local" | "merged" | "fallback" | "nearest" | "outside" | "nothing"
    detection_index: int = -1


def _contains(boxes: np.ndarray, x: float, y: float) -> np.ndarray:
    return (boxes[:, 0] <= x) & (x <= boxes[:, 0] + boxes[:, 2]) & (boxes[:, 1] <= y) & (y <= boxes[:, 1] + boxes[:, 3])


def _centredness(boxes: np.ndarray, x: float, y: float) -> np.ndarray:
    """1 - the click's offset from the centre in half-sides (Chebyshev), in [0, 1]."""
    cx, cy = boxes[:, 0] + boxes[:, 2] / 2, boxes[:, 1] + boxes[:, 3] / 2
    # half-sides + 1 px: a click on a box's border pixel is on the object (pixel quantisation)
    r = np.maximum(np.abs(x - cx) / (boxes[:, 2] / 2 + 1.0), np.abs(y - cy) / (boxes[:, 3] / 2 + 1.0))
    return np.clip(1.0 - r, 0.0, 1.0)


def _rect_sums(ii: np.ndarray, x0, y0, x1, y1):
    H, W = ii.shape[0] - 1, ii.shape[1] - 1
    x0 = np.clip(np.round(x0), 0, W).astype(int); x1 = np.clip(np.round(x1), 0, W).astype(int)
    y0 = np.clip(np.round(y0), 0, H).astype(int); y1 = np.clip(np.round(y1), 0, H).astype(int)
    return ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0], np.maximum((x1 - x0) * (y1 - y0), 0)


def _lab_contrast(image_bgr: np.ndarray, boxes: np.ndarray, normalised: bool = False) -> np.ndarray:
    """Lab distance between each box's mean colour and its ring's (``normalised``: squared and
    divided by the ring's colour variance + 1), computed on the crop the boxes and rings cover."""
    if len(boxes) == 0:
        return np.zeros(0)
    H, W = image_bgr.shape[:2]
    m = 1.0 + RING
    x0 = int(max(0, np.floor((boxes[:, 0] - RING * boxes[:, 2]).min()) - 1))
    y0 = int(max(0, np.floor((boxes[:, 1] - RING * boxes[:, 3]).min()) - 1))
    x1 = int(min(W, np.ceil((boxes[:, 0] + m * boxes[:, 2]).max()) + 1))
    y1 = int(min(H, np.ceil((boxes[:, 1] + m * boxes[:, 3]).max()) + 1))
    lab = cv2.cvtColor(image_bgr[y0:y1, x0:x1], cv2.COLOR_BGR2LAB).astype(np.float64)
    ii = cv2.integral(lab, sdepth=cv2.CV_64F)
    bx, by, bw, bh = boxes[:, 0] - x0, boxes[:, 1] - y0, boxes[:, 2], boxes[:, 3]
    si, ai = _rect_sums(ii, bx, by, bx + bw, by + bh)
    so, ao = _rect_sums(ii, bx - RING * bw, by - RING * bh, bx + m * bw, by + m * bh)
    ar = ao - ai
    inner = si / np.maximum(ai, 1)[:, None]
    ring = (so - si) / np.maximum(ar, 1)[:, None]
    d2 = ((inner - ring) ** 2).sum(axis=1)
    if normalised:
        ii2 = cv2.integral(lab * lab, sdepth=cv2.CV_64F)
        qi, _ = _rect_sums(ii2, bx, by, bx + bw, by + bh)
        qo, _ = _rect_sums(ii2, bx - RING * bw, by - RING * bh, bx + m * bw, by + m * bh)
        var_ring = np.maximum((qo - qi) / np.maximum(ar, 1)[:, None] - ring ** 2, 0.0).sum(axis=1)
        out = d2 / (var_ring + 1.0)
    else:
        out = np.sqrt(d2)
    return np.where((ai > 0) & (ar > 0), out, 0.0)


def palette_integral(image_bgr: np.ndarray) -> np.ndarray:
    """Integral images ``(H + 1, W + 1, K)`` of the one-hot of each pixel's palette colour: the
    frame's Lab colours as ``PALETTE_COLOURS`` k-means centres (fitted on a regular grid of
    ``PALETTE_SAMPLES`` pixels, farthest-point initialised from the sample nearest the mean:
    deterministic, no global RNG), so a box's colour histogram is four lookups."""
    lab = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2LAB).astype(np.float32)
    H, W = lab.shape[:2]
    step = max(1, int(math.sqrt(H * W / PALETTE_SAMPLES)))
    pts = lab[step // 2::step, step // 2::step].reshape(-1, 3)
    cent = [pts[int(np.argmin(((pts - pts.mean(axis=0)) ** 2).sum(axis=1)))]]
    d = ((pts - cent[0]) ** 2).sum(axis=1)
    for _ in range(PALETTE_COLOURS - 1):
        cent.append(pts[int(np.argmax(d))])
        d = np.minimum(d, ((pts - cent[-1]) ** 2).sum(axis=1))
    c = np.array(cent)
    for _ in range(PALETTE_ITERATIONS):
        lbl = (-2 * pts @ c.T + (c ** 2).sum(axis=1)).argmin(axis=1)
        for k in range(PALETTE_COLOURS):
            if (lbl == k).any():
                c[k] = pts[lbl == k].mean(axis=0)
    lbl = (-2 * lab.reshape(-1, 3) @ c.T + (c ** 2).sum(axis=1)).argmin(axis=1).reshape(H, W)
    ii = np.empty((H + 1, W + 1, PALETTE_COLOURS), np.int32)
    for k in range(PALETTE_COLOURS):  # cv2.integral per colour: a third of numpy's two cumsums' time
        ii[..., k] = cv2.integral((lbl == k).view(np.uint8), sdepth=cv2.CV_32S)
    return ii


def _hist_contrast(ii: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Total-variation distance (0..1) between the palette histograms of each box and of its ring
    (``RING`` of its longer side wide on every side): the share of the box's pixels whose colours
    the ring lacks.  Unlike the mean-colour distance it does not fall when a box gathers differently
    coloured parts (a jogger's white top and dark trousers average to the kerb's grey).  The ring is
    as wide above and below a box as beside it: "around" does not depend on the box's shape, and a
    ring 25 % of a flat part's height sees only the thin stripes next to it, not the same shirt just
    beyond them (the simulator's runner: a 37x16 shirt band between a 4 px stripe and the trousers
    had no colour in common with its 4 px ring, so it out-scored the whole runner)."""
    if len(boxes) == 0:
        return np.zeros(0)
    bx, by, bw, bh = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
    r = RING * np.maximum(bw, bh)  # isotropic: a flat band's ring is not 25 % of its height thin
    hi, _ = _rect_sums(ii, bx, by, bx + bw, by + bh)
    ho, _ = _rect_sums(ii, bx - r, by - r, bx + bw + r, by + bh + r)
    hi, ho = hi.astype(np.float64), (ho - hi).astype(np.float64)
    ni, no = hi.sum(axis=1), ho.sum(axis=1)
    tv = np.maximum(hi / np.maximum(ni, 1)[:, None] - ho / np.maximum(no, 1)[:, None], 0.0).sum(axis=1)
    return np.where((ni > 0) & (no > 0), tv, 0.0)


def window_proposals(image_bgr: np.ndarray, x: float, y: float, generator: ProposalGenerator | None = None) -> np.ndarray:
    """Native-resolution proposals of click-centred windows (with or without the click) that are not
    cut by their window (a box on an inner window edge is part of something larger)."""
    gen = generator or ProposalGenerator()
    H, W = image_bgr.shape[:2]
    out = []
    for side in WINDOW_SIDES_PX:
        x0, y0 = int(max(0, math.floor(x - side / 2))), int(max(0, math.floor(y - side / 2)))
        x1, y1 = int(min(W, math.ceil(x + side / 2))), int(min(H, math.ceil(y + side / 2)))
        b = gen.propose_window(image_bgr, (x0, y0, x1, y1), WINDOW_MAX_SIDE_PX, colour=True).astype(np.float64)
        if len(b):
            cut = (((b[:, 0] <= x0 + 1) & (x0 > 0)) | ((b[:, 1] <= y0 + 1) & (y0 > 0))
                   | ((b[:, 0] + b[:, 2] >= x1 - 1) & (x1 < W)) | ((b[:, 1] + b[:, 3] >= y1 - 1) & (y1 < H)))
            out.append(b[~cut])
        if x0 == 0 and y0 == 0 and x1 == W and y1 == H:
            break  # the window is the whole image: larger ones add nothing
    return np.concatenate(out) if out else np.zeros((0, 4))


def _support(boxes: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """Soft count of near-duplicates: sum over the pool of IoU^2 (in blocks: the pool can be large)."""
    out = np.zeros(len(boxes))
    for k in range(0, len(boxes), 1024):
        out[k:k + 1024] = (iou_xywh(boxes[k:k + 1024], pool) ** 2).sum(axis=1)
    return out


def merge_parts(image_bgr: np.ndarray, box: np.ndarray, support: float, proposals: np.ndarray,
                x: float, y: float) -> tuple[np.ndarray, int]:
    """The best-scoring union of ``box`` with the proposals around it (the whole, not a part).

    A whole is grown from ``box`` by parts: proposals beside the click (one that contains the click
    was a candidate, and lost to ``box``) that touch or overlap the box, are not inside it and reach
    more than a pixel beyond it (pixel quantisation, as the touch test).  A union is scored like a
    candidate except for its support: each of its pixels takes the support of the part that brought
    it in, at most ``box``'s (a whole is not found more often than the clicked part: a large ground
    structure around a tiny target is found in more windows than the target), 0 where no part
    covers it, and the union's support is their mean -- the part's when the parts tile the union (a
    shirt band, the stripe above it, the shirt above that, the head and the trousers), less for boxes
    at an angle, whose union is mostly neither.  Its contrast is :func:`_hist_contrast` (the
    chosen box is rescored with it: the unions compete with it on one scale).  The search is not greedy: a walker's shirt band
    plus the stripe above it is less of an object than the band, the whole figure more, so each
    step keeps the ``MERGE_BEAM`` best unions (each box once, by its best way), grown from the
    previous step's, for up to ``MAX_MERGES`` steps; the best-scoring box seen (``box`` itself
    included) is returned with the number of steps to it.  The beam ranks unions by support x
    contrast, without the centredness: a whole centred on the click is reached through unions that
    are not (a runner clicked at his middle grows by his upper half before his legs, and that union's
    centre is a quarter of his height above the click), so centredness judges the unions, not the
    steps to them."""
    if not len(proposals):
        return box, 0
    parts = np.unique(proposals, axis=0)
    psup = np.minimum(_support(parts, proposals), support)  # p's near-duplicates among all the proposals
    keep = ~_contains(parts, x, y)
    parts, psup = parts[keep], psup[keep]
    if not len(parts):
        return box, 0
    pa = parts[:, 2] * parts[:, 3]
    ii = palette_integral(image_bgr)
    score = support * float(_hist_contrast(ii, box[None])[0]) * float(_centredness(box[None], x, y)[0]) ** 2
    beam = [(box, support * box[2] * box[3])]  # a box, the sum over its pixels of their part's support
    best, merges = box, 0
    for step in range(1, MAX_MERGES + 1):
        grown = [g for g in (_grow(ii, bx, mass, parts, psup, pa, x, y) for bx, mass in beam) if g is not None]
        if not grown:
            break
        u, um, us, uk = (np.concatenate(c) for c in zip(*grown))
        order = np.argsort(-uk, kind="stable")
        _, first = np.unique(np.round(u[order], 3), axis=0, return_index=True)  # a box's best-ranked way
        first = order[np.sort(first)][:MERGE_BEAM]
        beam = [(u[i], float(um[i])) for i in first]
        j = int(np.argmax(us))
        if us[j] > score:
            best, score, merges = u[j], float(us[j]), step
    return best, merges


def _grow(ii, bx, mass, parts, psup, pa, x, y):
    """One growth step of ``bx`` (its support mass ``mass``): the unions with the parts that touch
    it, are not inside it and reach more than a pixel beyond it -> (unions, their masses, their
    scores, their beam ranks), or None when no part does."""
    ba = bx[2] * bx[3]
    ix = np.clip(np.minimum(bx[0] + bx[2], parts[:, 0] + parts[:, 2]) - np.maximum(bx[0], parts[:, 0]), 0, None)
    iy = np.clip(np.minimum(bx[1] + bx[3], parts[:, 1] + parts[:, 3]) - np.maximum(bx[1], parts[:, 1]), 0, None)
    inter = ix * iy
    # touching: the gap on each axis is at most 1 px; and reaching more than a pixel beyond the box
    gx = np.maximum(bx[0], parts[:, 0]) - np.minimum(bx[0] + bx[2], parts[:, 0] + parts[:, 2])
    gy = np.maximum(bx[1], parts[:, 1]) - np.minimum(bx[1] + bx[3], parts[:, 1] + parts[:, 3])
    adds = ((parts[:, 0] < bx[0] - 1.0) | (parts[:, 1] < bx[1] - 1.0)
            | (parts[:, 0] + parts[:, 2] > bx[0] + bx[2] + 1.0) | (parts[:, 1] + parts[:, 3] > bx[1] + bx[3] + 1.0))
    ok = (gx <= 1.0) & (gy <= 1.0) & adds & (inter < ba - 1e-6)
    if not ok.any():
        return None
    p = parts[ok]
    x0, y0 = np.minimum(bx[0], p[:, 0]), np.minimum(bx[1], p[:, 1])
    x1, y1 = np.maximum(bx[0] + bx[2], p[:, 0] + p[:, 2]), np.maximum(bx[1] + bx[3], p[:, 1] + p[:, 3])
    u = np.stack([x0, y0, x1 - x0, y1 - y0], axis=1)
    umass = mass + psup[ok] * (pa[ok] - inter[ok])
    uk = umass / (u[:, 2] * u[:, 3]) * _hist_contrast(ii, u)  # the beam's rank: support x contrast
    return u, umass, uk * _centredness(u, x, y) ** 2, uk


def fallback_box(image_bgr: np.ndarray, x: float, y: float) -> np.ndarray:
    """The click-centred box (4 px .. frame size, 3 aspects) with the highest variance-normalised
    centre-surround Lab contrast."""
    H, W = image_bgr.shape[:2]
    boxes = []
    s = FALLBACK_MIN_SIDE_PX
    while s <= 2 * max(W, H):
        for a in FALLBACK_ASPECTS:
            w, h = s * math.sqrt(a), s / math.sqrt(a)
            if w <= W and h <= H:
                boxes.append([x - w / 2, y - h / 2, w, h])
        s *= FALLBACK_STEP
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not len(b):
        return np.array([x - 0.5, y - 0.5, 1.0, 1.0])
    return b[int(np.argmax(_lab_contrast(image_bgr, b, normalised=True)))]


def click_start(image_bgr: np.ndarray | None, detections, x_px: float, y_px: float) -> ClickStart:
    """The start box for a click at (x_px, y_px) (full-frame pixels); pure, deterministic."""
    if image_bgr is not None:
        H, W = image_bgr.shape[:2]
    elif detections is not None:
        W, H = detections.image_size_wh_px
    else:
        return ClickStart(None, "nothing")
    if not (math.isfinite(x_px) and math.isfinite(y_px)) or not (0 <= x_px < W and 0 <= y_px < H):
        return ClickStart(None, "outside")
    x, y = float(x_px), float(y_px)
    dets = np.zeros((0, 4))
    if detections is not None and len(detections):
        dets = np.asarray(detections.boxes_xywh_px, np.float64).reshape(-1, 4)
    ok = np.all(np.isfinite(dets), axis=1) & (dets[:, 2] > 0) & (dets[:, 3] > 0)
    inside = np.flatnonzero(ok & _contains(np.where(ok[:, None], dets, 0.0), x, y))
    if image_bgr is None:
        if len(inside):
            cand = dets[inside]
            score = _support(cand, cand) * _centredness(cand, x, y) ** 2
            i = int(inside[int(np.argmax(score))])
            return ClickStart(dets[i].copy(), "detection", i)
        if not ok.any():
            return ClickStart(None, "nothing")
        c = dets[:, :2] + dets[:, 2:] / 2
        i = int(np.argmin(np.where(ok, np.hypot(c[:, 0] - x, c[:, 1] - y), np.inf)))
        return ClickStart(dets[i].copy(), "nearest", i)
    props = window_proposals(image_bgr, x, y)
    local = props[_contains(props, x, y)]
    cand = np.concatenate([dets[inside], local]) if len(inside) else local
    if not len(cand):
        return ClickStart(fallback_box(image_bgr, x, y), "fallback")
    support = _support(cand, cand)
    score = support * _lab_contrast(image_bgr, cand) ** 0.25 * _centredness(cand, x, y) ** 2
    k = int(np.argmax(score))
    if not score[k] > 0:  # every candidate is flat against its ring (or has the click on its border)
        return ClickStart(fallback_box(image_bgr, x, y), "fallback")
    pool = np.concatenate([props, dets[inside]]) if len(inside) else props
    box, merges = merge_parts(image_bgr, cand[k].copy(), float(support[k]), pool, x, y)
    if merges:
        return ClickStart(box, "merged")
    if k < len(inside):
        i = int(inside[k])
        return ClickStart(dets[i].copy(), "detection", i)
    return ClickStart(cand[k].copy(), "local")
