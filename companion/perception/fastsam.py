"""The fastsam backend: FastSAM-s / -x (YOLOv8-seg, one class) in our torch code.

Frames are letterboxed to the network input (default 544x960: a 544x960 camera frame goes in
unscaled), the batch (live frame + masked copy) runs in one forward pass, boxes are DFL-decoded
and reduced by class-agnostic NMS, masks come from protos x coefficients.  Feature maps: layers
2 / 15 / 18 / 21 (strides 4 / 8 / 16 / 32).  Weights: ``.pt`` through the restricted unpickler or
``.safetensors`` (:mod:`.checkpoint`), loaded strictly; random weights for benchmarks only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from companion.perception.base import FeatureMaps, RawDetections, torch_device
from companion.perception.checkpoint import infer_size, load_state_dict
from companion.perception.decode import PAD_VALUE, decode, letterbox, masks_from_protos, to_image_xywh
from companion.perception.errors import PerceptionError
from companion.perception.yolov8 import YoloV8Seg


def check_input_wh(input_wh: tuple[int, int]) -> tuple[int, int]:
    w, h = int(input_wh[0]), int(input_wh[1])
    if w % 32 or h % 32 or w < 64 or h < 64:
        raise PerceptionError(f"YOLOv8 input {w}x{h}: width and height must be multiples of 32 (>= 64)")
    return w, h


def load_network(path: str | Path, size: str | None = None) -> YoloV8Seg:
    """Build the network matching the checkpoint and load it strictly (PerceptionError on any mismatch)."""
    sd = load_state_dict(path)
    got, nc = infer_size(sd)
    if size is not None and size != got:
        raise PerceptionError(f"{path}: holds a FastSAM-{got} network but perception.model_size = {size!r}")
    net = YoloV8Seg(got, nc)
    try:
        net.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise PerceptionError(f"{path}: does not fit YOLOv8-seg-{got}: {str(e)[:600]}") from e
    return net.eval()


def postprocess(pred: np.ndarray, protos: np.ndarray, lb, nc: int, score_threshold: float, iou_threshold: float,
                max_detections: int, want_masks: bool = True):
    """One image's raw outputs -> (boxes xywh image px, scores, masks | None)."""
    xyxy, scores, coeffs = decode(pred, nc, score_threshold, iou_threshold, max_detections)
    boxes = to_image_xywh(xyxy, lb)
    masks = masks_from_protos(coeffs, protos, xyxy, lb) if want_masks else None
    ok = (boxes[:, 2] >= 1) & (boxes[:, 3] >= 1)
    return boxes[ok], scores[ok].astype(np.float32), (masks[ok] if masks is not None else None)


class FastSamDetector:
    mask_fill_bgr = (PAD_VALUE,) * 3

    def __init__(self, net: YoloV8Seg, input_wh: tuple[int, int] = (960, 544), device: str = "cpu",
                 score_threshold: float = 0.25, iou_threshold: float = 0.7, max_detections: int = 300,
                 masks: bool = True):
        self.input_wh = check_input_wh(input_wh)
        self.device = torch_device(device)
        self.net = net.eval().to(self.device)
        self.half = self.device.type == "cuda"
        if self.half:
            self.net = self.net.half()
        self.name = f"fastsam-{net.size}"
        self.nc = net.nc
        self.score_threshold, self.iou_threshold = float(score_threshold), float(iou_threshold)
        self.max_detections = int(max_detections)
        self.masks = masks

    @classmethod
    def from_checkpoint(cls, path, size: str | None = None, **kw) -> "FastSamDetector":
        return cls(load_network(path, size), **kw)

    @classmethod
    def random(cls, size: str = "s", seed: int = 0, **kw) -> "FastSamDetector":
        """Random weights (benchmarks: speed does not depend on the weights)."""
        torch.manual_seed(seed)
        return cls(YoloV8Seg(size, 1), **kw)

    def forward(self, images: Sequence[np.ndarray]):
        boxed = [letterbox(im, self.input_wh) for im in images]
        batch = np.stack([b[0] for b in boxed])
        with torch.inference_mode():
            x = torch.from_numpy(batch).to(self.device).permute(0, 3, 1, 2).flip(1)
            x = x.half() if self.half else x.float()
            out = self.net(x.div_(255.0))
        return out, [b[1] for b in boxed]

    def detect(self, images: Sequence[np.ndarray], prior_box_xywh_px: np.ndarray | None = None,
               need_boxes: Sequence[bool] | None = None, full_search: bool = False) -> list[RawDetections]:
        if not images:
            return []
        need = list(need_boxes) if need_boxes is not None else [True] * len(images)
        out, lbs = self.forward(images)
        pred = out["pred"].float().cpu().numpy()
        protos = out["protos"].float().cpu().numpy()
        maps = [out[k].float() for k in ("f4", "f8", "f16", "f32")]
        res = []
        for i, lb in enumerate(lbs):
            fm = FeatureMaps(maps=[m[i] for m in maps], scale_xy=(lb.r, lb.r), offset_xy=(lb.pad_x, lb.pad_y))
            if need[i]:
                b, s, mk = postprocess(pred[i], protos[i], lb, self.nc, self.score_threshold, self.iou_threshold,
                                       self.max_detections, self.masks)
            else:
                b, s, mk = np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), None
            res.append(RawDetections(boxes_xywh_px=b, scores=s, maps=fm, masks=mk))
        return res
