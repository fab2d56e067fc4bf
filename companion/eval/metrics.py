"""Single-object-tracking metrics, following ``shared/data/sot/README.md`` exactly.

Per frame a tracker gives a box or a failure.  A failure counts as IoU 0, and its centre is the
last reported position (for precision).  All frames count, the first included.

* success AUC: mean over the 21 IoU thresholds 0, 0.05, ..., 1 of the share of frames with
  IoU > threshold (so the threshold 0 point is the Overlap);
* precision@20: share of frames whose box centre lies within 20 px of the annotated centre;
* mean IoU; Overlap (paper): share of frames whose box overlaps the annotation (IoU > 0);
* Tracked (paper: share of the video tracked until its end): the share of frames before the first
  run of ``lost_run`` consecutive frames with IoU 0 (1.0 when there is none);
* fps: frames / tracker time (decoding excluded), and with decoding.
Frames without annotation (NaN: the target is out of view, UAV123 toolkit) are left out of every
metric above.  Two metrics of the tracker's *state* (issue 13, "honest state"), from ``reported``
(per frame: the tracker said it is tracking; a peer whenever it returns a box, companion only in
TRACKING, not while COASTING):

* false_tracking: share of the scored frames reported as tracked with IoU < 0.1;
* lost_recall: of the frames where the target is not there (IoU < 0.1, NaN-annotated frames
  included), the share NOT reported as tracked (coasting / lost); None when there is no such frame.
"""

from __future__ import annotations

import numpy as np

from companion.tracking.scoring import iou_pairwise

THRESHOLDS = np.linspace(0.0, 1.0, 21)


def frame_ious(pred_xywh: np.ndarray, gt_xywh: np.ndarray, failed: np.ndarray | None = None) -> np.ndarray:
    p = np.asarray(pred_xywh, float).reshape(-1, 4)
    g = np.asarray(gt_xywh, float).reshape(-1, 4)
    iou = iou_pairwise(np.nan_to_num(p, nan=0.0), np.nan_to_num(g, nan=0.0))
    bad = ~np.all(np.isfinite(p), axis=1)
    if failed is not None:
        bad |= np.asarray(failed, bool)
    iou[bad] = 0.0
    return iou


def centre_errors(pred_xywh: np.ndarray, gt_xywh: np.ndarray) -> np.ndarray:
    p = np.asarray(pred_xywh, float).reshape(-1, 4)
    g = np.asarray(gt_xywh, float).reshape(-1, 4)
    d = np.hypot(p[:, 0] + p[:, 2] / 2 - g[:, 0] - g[:, 2] / 2, p[:, 1] + p[:, 3] / 2 - g[:, 1] - g[:, 3] / 2)
    return np.where(np.isfinite(d), d, np.inf)


def success_curve(ious: np.ndarray) -> np.ndarray:
    ious = np.asarray(ious, float)
    if ious.size == 0:
        return np.zeros_like(THRESHOLDS)
    return np.array([(ious > t).mean() for t in THRESHOLDS])


def precision_curve(errors: np.ndarray, max_px: int = 50) -> np.ndarray:
    e = np.asarray(errors, float)
    if e.size == 0:
        return np.zeros(max_px + 1)
    return np.array([(e <= t).mean() for t in range(max_px + 1)])


def tracked_share(ious: np.ndarray, lost_run: int = 10) -> float:
    ious = np.asarray(ious, float)
    n = ious.size
    if n == 0:
        return 0.0
    run = 0
    for i, v in enumerate(ious):
        run = run + 1 if v <= 0.0 else 0
        if run >= lost_run:
            return (i - lost_run + 1) / n
    return 1.0


OFF_TARGET_IOU = 0.1  # below this IoU a reported box is not on the target (false_tracking, lost_recall)


def state_metrics(all_ious: np.ndarray, keep: np.ndarray, reported: np.ndarray) -> dict:
    """false_tracking, lost_recall (see the module docstring) and the frame counts behind them."""
    rep = np.asarray(reported, bool)
    off = ~np.asarray(keep, bool) | (np.asarray(all_ious, float) < OFF_TARGET_IOU)
    n_scored = int(np.count_nonzero(keep))
    false_n = int(np.count_nonzero(rep & off & keep))
    n_off = int(np.count_nonzero(off))
    return {"false_tracking": false_n / n_scored if n_scored else 0.0,
            "lost_recall": float(np.count_nonzero(off & ~rep)) / n_off if n_off else None,
            "off_target_frames": n_off}


def sequence_metrics(pred_xywh, gt_xywh, failed=None, track_s: float = 0.0, decode_s: float = 0.0,
                     lost_run: int = 10, reported=None) -> dict:
    """Metrics of one tracker on one sequence -> a dict (curves included, as lists).  ``reported``
    (per frame, bool): the tracker said it is tracking (default: not ``failed``)."""
    p = np.asarray(pred_xywh, float).reshape(-1, 4)
    g = np.asarray(gt_xywh, float).reshape(-1, 4)
    keep = np.all(np.isfinite(g), axis=1)
    fl = np.zeros(len(p), bool) if failed is None else np.asarray(failed, bool)
    all_ious = frame_ious(p, g, fl)
    ious = all_ious[keep]
    errs = centre_errors(p, g)[keep]
    succ = success_curve(ious)
    prec = precision_curve(errs)
    n = len(p)
    return {
        "frames": int(n),
        "success_auc": float(succ.mean()),
        "precision_20px": float(prec[20]),
        "mean_iou": float(ious.mean()) if ious.size else 0.0,
        "overlap": float((ious > 0).mean()) if ious.size else 0.0,
        "tracked": float(tracked_share(ious, lost_run)),
        "fps": float(n / track_s) if track_s > 0 else 0.0,
        "fps_incl_decode": float(n / (track_s + decode_s)) if track_s + decode_s > 0 else 0.0,
        "success_curve": [float(x) for x in succ],
        "precision_curve": [float(x) for x in prec],
        **state_metrics(all_ious, keep, ~fl if reported is None else reported),
    }


SCALAR_KEYS = ("success_auc", "precision_20px", "mean_iou", "overlap", "tracked", "fps", "fps_incl_decode")


def mean_metrics(per_seq: list[dict]) -> dict:
    """Unweighted mean over sequences (as the README's mean row)."""
    if not per_seq:
        return {}
    out = {k: float(np.mean([m[k] for m in per_seq])) for k in SCALAR_KEYS}
    out["false_tracking"] = float(np.mean([m.get("false_tracking", 0.0) for m in per_seq]))
    lr = [m["lost_recall"] for m in per_seq if m.get("lost_recall") is not None]
    out["lost_recall"] = float(np.mean(lr)) if lr else None  # over the sequences with an off-target frame
    out["frames"] = int(sum(m["frames"] for m in per_seq))
    out["sequences"] = len(per_seq)
    out["success_curve"] = [float(x) for x in np.mean([m["success_curve"] for m in per_seq], axis=0)]
    out["precision_curve"] = [float(x) for x in np.mean([m["precision_curve"] for m in per_seq], axis=0)]
    return out
