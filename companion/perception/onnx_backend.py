"""The onnx backend: the YOLOv8-seg network exported by ``tools/export_detector.py``, on ONNX Runtime.

Providers: TensorRT, then CUDA, when present and ``device`` is not "cpu"; else CPU.  The ONNX
file has a dynamic batch axis (live frame + masked copy run as one batch) and a fixed input size,
read from the file; outputs ``pred``, ``protos``, ``f4``, ``f8``, ``f16``, ``f32``
(:mod:`.yolov8`).  Decoding is shared with the torch backend (:mod:`.decode`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from companion.perception.base import FeatureMaps, RawDetections
from companion.perception.decode import PAD_VALUE, letterbox
from companion.perception.errors import PerceptionError
from companion.perception.fastsam import postprocess
from companion.perception.yolov8 import OUTPUT_NAMES


def providers_for(device: str) -> list[str]:
    import onnxruntime as ort

    have = ort.get_available_providers()
    want = [] if device == "cpu" else ["TensorrtExecutionProvider", "CUDAExecutionProvider"]
    return [p for p in want if p in have] + ["CPUExecutionProvider"]


class OnnxDetector:
    mask_fill_bgr = (PAD_VALUE,) * 3

    def __init__(self, path: str | Path, device: str = "cpu", score_threshold: float = 0.25,
                 iou_threshold: float = 0.7, max_detections: int = 300, threads: int = 0, masks: bool = True):
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise PerceptionError("onnx backend needs onnxruntime (pip install companion[onnx])") from e
        path = Path(path)
        opts = ort.SessionOptions()
        if threads > 0:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=providers_for(device))
        except Exception as e:
            raise PerceptionError(f"{path}: not a loadable ONNX model ({type(e).__name__}: {str(e)[:300]})") from e
        outs = [o.name for o in self.session.get_outputs()]
        if outs != list(OUTPUT_NAMES):
            raise PerceptionError(f"{path}: outputs {outs}, expected {list(OUTPUT_NAMES)} (export with tools/export_detector.py)")
        shape = self.session.get_inputs()[0].shape
        if len(shape) != 4 or not all(isinstance(s, int) for s in shape[2:]):
            raise PerceptionError(f"{path}: input shape {shape}: expected (batch, 3, H, W) with fixed H, W")
        self.input_name = self.session.get_inputs()[0].name
        self.input_wh = (int(shape[3]), int(shape[2]))
        meta = self.session.get_modelmeta().custom_metadata_map
        self.nc = int(meta.get("nc", 1))
        self.name = f"onnx-{meta.get('size', '?')}"
        self.providers = self.session.get_providers()
        self.score_threshold, self.iou_threshold = float(score_threshold), float(iou_threshold)
        self.max_detections = int(max_detections)
        self.masks = masks

    def run(self, batch_nchw: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(OUTPUT_NAMES, self.session.run(None, {self.input_name: batch_nchw})))

    def detect(self, images: Sequence[np.ndarray], prior_box_xywh_px: np.ndarray | None = None,
               need_boxes: Sequence[bool] | None = None, full_search: bool = False) -> list[RawDetections]:
        if not images:
            return []
        need = list(need_boxes) if need_boxes is not None else [True] * len(images)
        boxed = [letterbox(im, self.input_wh) for im in images]
        batch = np.ascontiguousarray(np.stack([b[0] for b in boxed])[..., ::-1].transpose(0, 3, 1, 2),
                                     dtype=np.float32) / np.float32(255.0)
        out = self.run(batch)
        res = []
        for i, (_, lb) in enumerate(boxed):
            fm = FeatureMaps(maps=[torch.from_numpy(out[k][i]) for k in ("f4", "f8", "f16", "f32")],
                             scale_xy=(lb.r, lb.r), offset_xy=(lb.pad_x, lb.pad_y))
            if need[i]:
                b, s, mk = postprocess(out["pred"][i], out["protos"][i], lb, self.nc, self.score_threshold,
                                       self.iou_threshold, self.max_detections, self.masks)
            else:
                b, s, mk = np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), None
            res.append(RawDetections(boxes_xywh_px=b, scores=s, maps=fm, masks=mk))
        return res
