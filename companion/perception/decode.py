"""YOLOv8-seg post-processing without torchvision: letterbox, class-agnostic NMS, masks.

All numpy (or torch for the mask product), so the torch and ONNX Runtime backends share it.
Boxes come out as (x, y, w, h) in pixels of the ORIGINAL image (letterbox undone, clipped).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PAD_VALUE = 114  # ultralytics' letterbox grey


@dataclass(frozen=True)
class Letterbox:
    """Image (W, H) -> network input (w, h): uniform scale ``r``, then padding (pad_x, pad_y)."""

    r: float
    pad_x: float
    pad_y: float
    net_wh: tuple[int, int]
    image_wh: tuple[int, int]


def letterbox_params(image_wh: tuple[int, int], net_wh: tuple[int, int]) -> Letterbox:
    W, H = image_wh
    w, h = net_wh
    r = min(w / W, h / H)
    nw, nh = int(round(W * r)), int(round(H * r))
    return Letterbox(r=r, pad_x=(w - nw) / 2, pad_y=(h - nh) / 2, net_wh=(w, h), image_wh=(W, H))


def letterbox(image_bgr: np.ndarray, net_wh: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio and pad with grey to ``net_wh`` (centred)."""
    H, W = image_bgr.shape[:2]
    lb = letterbox_params((W, H), net_wh)
    nw, nh = int(round(W * lb.r)), int(round(H * lb.r))
    img = image_bgr if (nw, nh) == (W, H) else cv2.resize(image_bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
    if (nw, nh) == tuple(net_wh):
        return img, lb
    top, left = int(round(lb.pad_y - 0.1)), int(round(lb.pad_x - 0.1))
    bottom, right = net_wh[1] - nh - top, net_wh[0] - nw - left
    img = cv2.copyMakeBorder(img, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)
    return img, Letterbox(r=lb.r, pad_x=float(left), pad_y=float(top), net_wh=lb.net_wh, image_wh=lb.image_wh)


def nms_xyxy(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, max_keep: int) -> np.ndarray:
    """Greedy non-maximum suppression (class-agnostic).  Returns kept indices, best score first."""
    order = np.argsort(-scores, kind="stable")
    x1, y1, x2, y2 = boxes[:, 0], boxes[:, 1], boxes[:, 2], boxes[:, 3]
    areas = np.maximum(x2 - x1, 0) * np.maximum(y2 - y1, 0)
    keep = []
    while order.size and len(keep) < max_keep:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        iw = np.clip(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0, None)
        ih = np.clip(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0, None)
        inter = iw * ih
        iou = inter / np.maximum(areas[i] + areas[rest] - inter, 1e-9)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def decode(pred: np.ndarray, nc: int, score_threshold: float, iou_threshold: float, max_det: int,
           max_candidates: int = 3000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's ``pred`` (4 + nc + 32, A) -> (boxes xyxy in network px, scores, mask coefficients)."""
    p = np.asarray(pred, np.float32)
    cls = p[4:4 + nc]
    score = cls.max(0) if nc > 1 else cls[0]
    idx = np.nonzero(score > score_threshold)[0]
    if idx.size > max_candidates:
        idx = idx[np.argsort(-score[idx], kind="stable")[:max_candidates]]
    if idx.size == 0:
        return np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), np.zeros((0, p.shape[0] - 4 - nc), np.float32)
    cx, cy, w, h = p[0, idx], p[1, idx], p[2, idx], p[3, idx]
    xyxy = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], 1)
    keep = nms_xyxy(xyxy, score[idx], iou_threshold, max_det)
    sel = idx[keep]
    return xyxy[keep], score[sel], p[4 + nc:, sel].T.copy()


def to_image_xywh(xyxy_net: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Network-input xyxy -> original-image (x, y, w, h), clipped to the image."""
    W, H = lb.image_wh
    b = np.asarray(xyxy_net, np.float32).reshape(-1, 4).copy()
    b[:, [0, 2]] = np.clip((b[:, [0, 2]] - lb.pad_x) / lb.r, 0, W)
    b[:, [1, 3]] = np.clip((b[:, [1, 3]] - lb.pad_y) / lb.r, 0, H)
    return np.stack([b[:, 0], b[:, 1], b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]], 1).astype(np.float32)


def masks_from_protos(coeffs: np.ndarray, protos: np.ndarray, xyxy_net: np.ndarray, lb: Letterbox) -> np.ndarray:
    """(N, 32) coefficients x (32, mh, mw) protos -> (N, mh', mw') bool masks of the image area.

    Sigmoid(coeffs @ protos) > 0.5, cropped to each box, at proto resolution (1/4 of the network
    input), with the letterbox padding cut away so that the masks cover the original image.
    """
    n = coeffs.shape[0]
    c, mh, mw = protos.shape
    if n == 0:
        return np.zeros((0, mh, mw), bool)
    logits = (coeffs @ protos.reshape(c, -1)).reshape(n, mh, mw)
    sx, sy = mw / lb.net_wh[0], mh / lb.net_wh[1]
    xs = np.arange(mw)[None, None, :] + 0.5
    ys = np.arange(mh)[None, :, None] + 0.5
    b = xyxy_net.reshape(-1, 4)
    inside = ((xs >= (b[:, 0] * sx)[:, None, None]) & (xs < (b[:, 2] * sx)[:, None, None])
              & (ys >= (b[:, 1] * sy)[:, None, None]) & (ys < (b[:, 3] * sy)[:, None, None]))
    m = (logits > 0.0) & inside  # sigmoid > 0.5
    x0, y0 = int(round(lb.pad_x * sx)), int(round(lb.pad_y * sy))
    x1 = mw - int(round((lb.net_wh[0] - lb.pad_x - lb.image_wh[0] * lb.r) * sx))
    y1 = mh - int(round((lb.net_wh[1] - lb.pad_y - lb.image_wh[1] * lb.r) * sy))
    return m[:, y0:max(y1, y0 + 1), x0:max(x1, x0 + 1)]
