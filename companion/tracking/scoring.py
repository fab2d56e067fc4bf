"""Association scores (method.md section 2), vectorised over all boxes.

Boxes are ``(x_left, y_top, w, h)`` in pixels.  The combined score of box ``b_i`` is::

    s(b_i) = λ_IOU IOU(b_last, b_i) + λ_EKF IOU(b_pred, b_i) + λ_MAP cos(F_memory, F_{b_i})

With no features (or no memory yet) the appearance term is 0.  Boxes that are not finite or have
no area score ``-inf`` so they can never be chosen.
"""

from __future__ import annotations

import numpy as np


def valid_boxes(boxes_xywh: np.ndarray) -> np.ndarray:
    """(N,) bool: finite boxes with positive width and height."""
    b = np.asarray(boxes_xywh, dtype=float).reshape(-1, 4)
    return np.all(np.isfinite(b), axis=1) & (b[:, 2] > 0) & (b[:, 3] > 0)


def box_or_none(b) -> np.ndarray | None:
    """One box as a float (4,) array, or None when it is missing, not finite or has no area."""
    if b is None:
        return None
    a = np.asarray(b, dtype=float).reshape(-1)
    if a.size != 4 or not np.all(np.isfinite(a)) or a[2] <= 0 or a[3] <= 0:
        return None
    return a


def iou_one_to_many(box_xywh: np.ndarray | None, boxes_xywh: np.ndarray) -> np.ndarray:
    """IOU of one box with each of N boxes -> (N,), 0 where undefined."""
    b = np.asarray(boxes_xywh, dtype=float).reshape(-1, 4)
    if box_xywh is None or b.shape[0] == 0:
        return np.zeros(b.shape[0])
    a = np.asarray(box_xywh, dtype=float).reshape(4)
    if not np.all(np.isfinite(a)) or a[2] <= 0 or a[3] <= 0:
        return np.zeros(b.shape[0])
    ix = np.minimum(a[0] + a[2], b[:, 0] + b[:, 2]) - np.maximum(a[0], b[:, 0])
    iy = np.minimum(a[1] + a[3], b[:, 1] + b[:, 3]) - np.maximum(a[1], b[:, 1])
    inter = np.clip(ix, 0, None) * np.clip(iy, 0, None)
    union = a[2] * a[3] + b[:, 2] * b[:, 3] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(union > 0, inter / union, 0.0)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def iou_pairwise(a_xywh: np.ndarray, b_xywh: np.ndarray) -> np.ndarray:
    """Element-wise IOU of two (N, 4) arrays -> (N,) (used by the metrics)."""
    a = np.asarray(a_xywh, dtype=float).reshape(-1, 4)
    b = np.asarray(b_xywh, dtype=float).reshape(-1, 4)
    ix = np.minimum(a[:, 0] + a[:, 2], b[:, 0] + b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    iy = np.minimum(a[:, 1] + a[:, 3], b[:, 1] + b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    inter = np.clip(ix, 0, None) * np.clip(iy, 0, None)
    union = np.clip(a[:, 2], 0, None) * np.clip(a[:, 3], 0, None) + np.clip(b[:, 2], 0, None) * np.clip(b[:, 3], 0, None) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(union > 0, inter / union, 0.0)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def cosine_to_many(memory: np.ndarray | None, features: np.ndarray | None) -> np.ndarray | None:
    """cos(memory, F_i) for each row of ``features`` -> (N,), or None when either is missing."""
    if memory is None or features is None:
        return None
    f = np.asarray(features, dtype=np.float32)
    if f.ndim != 2 or f.shape[0] == 0 or f.shape[1] != np.asarray(memory).shape[-1]:
        return None
    m = np.asarray(memory, dtype=np.float32).reshape(-1)
    mn = float(np.linalg.norm(m))
    if not np.isfinite(mn) or mn < 1e-12:
        return None
    fn = np.linalg.norm(f, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (f @ m) / (fn * mn)
    return np.nan_to_num(c, nan=0.0, posinf=0.0, neginf=0.0).astype(float)


def combined_scores(
    boxes_xywh: np.ndarray,
    last_box: np.ndarray | None,
    pred_box: np.ndarray | None,
    memory: np.ndarray | None,
    features: np.ndarray | None,
    lambda_iou: float,
    lambda_ekf: float,
    lambda_map: float,
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The paper's s(b_i) for all boxes -> (scores (N,), terms {"iou", "ekf", "map"})."""
    b = np.asarray(boxes_xywh, dtype=float).reshape(-1, 4)
    n = b.shape[0]
    iou_last = iou_one_to_many(last_box, b) if lambda_iou else np.zeros(n)
    iou_pred = iou_one_to_many(pred_box, b) if lambda_ekf else np.zeros(n)
    cos = cosine_to_many(memory, features) if lambda_map else None
    if cos is None:
        cos = np.zeros(n)
    s = lambda_iou * iou_last + lambda_ekf * iou_pred + lambda_map * cos
    s = np.where(valid_boxes(b), s, -np.inf)
    return s, {"iou": iou_last, "ekf": iou_pred, "map": cos}


def gather_parts(box_xywh: np.ndarray, boxes_xywh: np.ndarray, ref_xywh: np.ndarray) -> np.ndarray:
    """``box`` grown by the proposals that complete it as a part of ``ref`` (the template's box):
    greedily the union with the proposal that raises the union's IOU with ``ref`` most, while one
    does.  Why: the proposal generator finds an object's parts more often than the object (a walker
    is one region above the shirt's stripe and one below; the click start's merge_parts), so the
    best-scoring proposal is a part, and blended with the template it pulls the box onto that part
    for good.  A union only grows towards ``ref``: a proposal outside it lowers the IOU and never
    joins, so ``box`` comes back unchanged where no part of ``ref`` is missing."""
    u = np.asarray(box_xywh, dtype=float).reshape(4)
    b = np.asarray(boxes_xywh, dtype=float).reshape(-1, 4)
    b = b[valid_boxes(b)]
    best = float(iou_one_to_many(ref_xywh, u[None])[0])
    while len(b):
        x0, y0 = np.minimum(u[0], b[:, 0]), np.minimum(u[1], b[:, 1])
        x1, y1 = np.maximum(u[0] + u[2], b[:, 0] + b[:, 2]), np.maximum(u[1] + u[3], b[:, 1] + b[:, 3])
        unions = np.stack([x0, y0, x1 - x0, y1 - y0], axis=1)
        v = iou_one_to_many(ref_xywh, unions)
        j = int(np.argmax(v))
        if not v[j] > best + 1e-9:
            break
        u, best = unions[j], float(v[j])
        b = np.delete(b, j, axis=0)
    return u
