"""Detector protocol, multi-scale feature sampling and the masked re-feed (method.md sections 1-2).

A :class:`Detector` turns a batch of BGR images into per-image class-agnostic boxes
(x, y, w, h in pixels of THAT image), scores, optional masks, and feature maps at strides
4, 8, 16, 32 of its network input.  :func:`features_at` samples every stride's map bilinearly at
given image points and concatenates them into one L2-normalised vector per point.

:class:`DetectorPerception` is the :class:`companion.protocols.Perception` built on any detector:
the target-masked copy of the frame (everything outside the mask box replaced by the detector's
neutral fill) goes through the network in the SAME batch as the live frame (the paper's
zero-extra-latency trick); its feature at the mask box centre is ``Detections.target_feature``.
A detector with ``masked_crop`` and ``detect_masked`` (the embedded one) re-feeds the masked copy
itself in the same call (a crop of box + margin, ``RawDetections.target_maps``).
Boxes beyond ``max_detections`` are dropped by score, except that a detector's ``priority`` boxes
(the proposals gated around the mask box) are kept first.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
import torch
import torch.nn.functional as F

from companion.messages import Detections, Frame
from companion.perception.errors import PerceptionError

STRIDES = (4, 8, 16, 32)


@dataclass
class FeatureMaps:
    """One image's feature maps, each (C_s, h_s, w_s) at ``strides`` of the network input.

    Image pixel (u, v) sits at network-input pixel (u * scale_xy[0] + offset_xy[0], v * scale_xy[1]
    + offset_xy[1]) (resize, then letterbox padding).
    """

    maps: list[torch.Tensor]
    scale_xy: tuple[float, float]
    offset_xy: tuple[float, float] = (0.0, 0.0)
    strides: tuple[int, ...] = STRIDES

    @property
    def dim(self) -> int:
        return int(sum(m.shape[0] for m in self.maps))


@dataclass
class RawDetections:
    """A detector's output for one image (boxes in pixels of that image)."""

    boxes_xywh_px: np.ndarray  # (N, 4) float32
    scores: np.ndarray  # (N,) float32
    maps: FeatureMaps
    masks: np.ndarray | None = None  # (N, h, w) bool, image area at reduced resolution
    # (N,) bool: boxes that survive the Perception's max_detections cap before any other
    # (the proposals gated around the prior box); None = rank by score only
    priority: np.ndarray | None = None
    # the maps of this image's target-masked copy, when the detector made them itself in the same
    # call (``detect_masked``: e.g. a crop of the masked copy; offset_xy places it in the image)
    target_maps: FeatureMaps | None = None


@runtime_checkable
class Detector(Protocol):
    """Batch of HxWx3 uint8 BGR images -> one :class:`RawDetections` per image.

    ``prior_box_xywh_px``: the previous / mask box of image 0, if any (a proposal backend may gate
    and refine around it; a network ignores it).  ``need_boxes[i]`` False: only image i's feature
    maps are wanted (the masked copy).  ``full_search``: image 0's proposals search the whole
    frame whatever the detector's own schedule (a re-detection; a network always sees it whole).
    ``mask_fill_bgr``: the neutral colour of masked pixels.
    """

    name: str
    mask_fill_bgr: tuple[int, int, int]

    def detect(
        self,
        images: Sequence[np.ndarray],
        prior_box_xywh_px: np.ndarray | None = None,
        need_boxes: Sequence[bool] | None = None,
        full_search: bool = False,
    ) -> list[RawDetections]: ...


def features_at(fm: FeatureMaps, points_px: np.ndarray) -> np.ndarray:
    """(N, 2) image points -> (N, D) float32 features, D = sum of the maps' channels.

    Bilinear sampling of each stride's map at the point (cell i covers input pixels
    [i*s, (i+1)*s), so its centre is (i + 0.5) * s), border clamped.  Each stride's part is
    L2-normalised on its own, then the concatenation is divided by sqrt(#strides): the result has
    unit norm and every stride weighs the same in a cosine similarity (raw magnitudes differ by
    orders of magnitude between strides, so a plain concatenation would be the deepest map alone).
    """
    pts = np.asarray(points_px, dtype=np.float32).reshape(-1, 2)
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, fm.dim), np.float32)
    sx, sy = fm.scale_xy
    ox, oy = fm.offset_xy
    net = torch.from_numpy(np.stack([pts[:, 0] * sx + ox, pts[:, 1] * sy + oy], axis=1))
    parts = []
    with torch.inference_mode():
        for m, s in zip(fm.maps, fm.strides):
            c, h, w = m.shape
            # map coordinates of the point, then grid_sample's normalised [-1, 1] (align_corners=False)
            gx = net[:, 0] / (s * w) * 2.0 - 1.0
            gy = net[:, 1] / (s * h) * 2.0 - 1.0
            grid = torch.stack([gx, gy], dim=1).to(m.device, torch.float32).view(1, 1, n, 2)
            v = F.grid_sample(m[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
            v = v.view(c, n).t()
            parts.append(F.normalize(v, dim=1, eps=1e-12))
        out = torch.cat(parts, dim=1) / float(np.sqrt(len(parts)))
    return out.cpu().numpy().astype(np.float32, copy=False)


def box_centres(boxes_xywh: np.ndarray) -> np.ndarray:
    b = np.asarray(boxes_xywh, dtype=np.float32).reshape(-1, 4)
    return np.stack([b[:, 0] + 0.5 * b[:, 2], b[:, 1] + 0.5 * b[:, 3]], axis=1)


def clip_box(box_xywh: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray | None:
    """The box clipped to the image, or None when nothing of it is inside (or it is not finite)."""
    b = np.asarray(box_xywh, dtype=np.float64).reshape(-1)
    if b.shape[0] != 4 or not np.all(np.isfinite(b)):
        return None
    w, h = size_wh
    x0, y0 = max(b[0], 0.0), max(b[1], 0.0)
    x1, y1 = min(b[0] + b[2], float(w)), min(b[1] + b[3], float(h))
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return None
    return np.array([x0, y0, x1 - x0, y1 - y0], np.float32)


def masked_copy(image: np.ndarray, box_xywh: np.ndarray, fill_bgr: tuple[int, int, int]) -> np.ndarray:
    """The image with everything outside the (clipped, integer-rounded) box set to ``fill_bgr``."""
    x, y, w, h = box_xywh
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    x1, y1 = int(np.ceil(x + w)), int(np.ceil(y + h))
    out = np.empty_like(image)
    out[...] = np.asarray(fill_bgr, dtype=image.dtype)
    out[y0:y1, x0:x1] = image[y0:y1, x0:x1]
    return out


class DetectorPerception:
    """:class:`companion.protocols.Perception` on top of a :class:`Detector` (thread-safe per call)."""

    def __init__(self, detector: Detector, max_detections: int = 300, masked_refeed: bool = True):
        self.detector = detector
        self.name = detector.name
        self.max_detections = int(max_detections)
        self.masked_refeed = bool(masked_refeed)
        # wall seconds of the last process() call by stage: the detector's own (``last_stages``, e.g.
        # proposals / backbone passes, which overlap in its threads), then sampling and the total
        self.last_stages: dict[str, float] = {}

    def process(self, frame: Frame, mask_box_xywh_px: np.ndarray | None = None,
                full_search: bool = False) -> Detections:
        t0 = time.perf_counter()
        img = frame.image_bgr
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise PerceptionError(f"frame {frame.seq}: expected an HxWx3 uint8 BGR image, got "
                                  f"{getattr(img, 'shape', None)} {getattr(img, 'dtype', None)}")
        size = frame.size_wh_px
        mask = clip_box(mask_box_xywh_px, size) if mask_box_xywh_px is not None else None
        images = [img]
        refeed = mask is not None and self.masked_refeed
        own = refeed and bool(getattr(self.detector, "masked_crop", False)) and hasattr(self.detector, "detect_masked")
        if refeed and not own:
            images.append(masked_copy(img, mask, self.detector.mask_fill_bgr))
        try:
            if own:  # the detector re-feeds the masked copy itself, in the same call (embedded: a crop)
                raws = [self.detector.detect_masked(img, mask, prior_box_xywh_px=mask, full_search=full_search)]
            else:
                raws = self.detector.detect(images, prior_box_xywh_px=mask, need_boxes=[True, False][: len(images)],
                                            full_search=full_search)
        except PerceptionError:
            raise
        except Exception as e:  # cv2.error, RuntimeError (torch / onnxruntime), ValueError: one clear error type
            raise PerceptionError(f"frame {frame.seq} ({img.shape[1]}x{img.shape[0]}): {self.name}: "
                                  f"{type(e).__name__}: {str(e)[:300]}") from e
        live = raws[0]
        boxes = np.asarray(live.boxes_xywh_px, np.float32).reshape(-1, 4)
        scores = np.asarray(live.scores, np.float32).reshape(-1)
        masks = live.masks
        if boxes.shape[0] > self.max_detections:
            rank = -scores.astype(np.float64)
            if live.priority is not None and len(live.priority) == len(scores):
                rank = rank - 10.0 * np.asarray(live.priority, bool)  # scores lie in [0, 1]
            keep = np.argsort(rank, kind="stable")[: self.max_detections]
            boxes, scores = boxes[keep], scores[keep]
            masks = masks[keep] if masks is not None else None
        t_sample = time.perf_counter()
        feats = features_at(live.maps, box_centres(boxes))
        target_feature = None
        if mask is not None:
            src = live.target_maps if own else (raws[1].maps if refeed else live.maps)
            target_feature = features_at(src, box_centres(mask[None]))[0]
        t1 = time.perf_counter()
        self.last_stages = {**getattr(self.detector, "last_stages", {}), "sampling_s": t1 - t_sample,
                            "process_s": t1 - t0}
        return Detections(
            t_s=frame.t_s,
            frame_seq=frame.seq,
            image_size_wh_px=size,
            boxes_xywh_px=boxes,
            scores=scores,
            features=feats,
            target_feature=target_feature,
            mask_box_xywh_px=mask,
            masks=masks,
            latency_s=t1 - t0,
        )


def torch_device(device: str) -> torch.device:
    """The profile's ``perception.device`` as a torch device; a clear PerceptionError at start-up
    for a malformed name or CUDA asked for where there is none."""
    try:
        dev = torch.device(device)
    except RuntimeError as e:
        raise PerceptionError(f"device {device!r}: {e}") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise PerceptionError(f"device {device!r} asked for but CUDA is not available")
    return dev
