"""The class-agnostic detector layer: ``build_perception(profile) -> Perception``.

Backends (``profile.perception.backend``):

* ``embedded`` (default, weight-free install): OpenCV MSER + Canny proposals, ImageNet
  EfficientNet-Lite0 feature maps at strides 4/8/16/32 (:mod:`.embedded`);
* ``fastsam``: YOLOv8-seg (FastSAM-s / -x) in our torch code, from a ``.pt`` (restricted unpickler)
  or ``.safetensors`` checkpoint (:mod:`.fastsam`);
* ``onnx``: the same network exported by ``tools/export_detector.py``, on ONNX Runtime (:mod:`.onnx_backend`);
* ``oracle``: the frame's true box plus noise, no features (:mod:`.oracle`).

Every :class:`~companion.protocols.Perception` returned gives boxes in pixels of the full camera
frame, L2-normalised features and the masked re-feed's ``target_feature``.  A missing, corrupt or
wrong-shape weights file raises :class:`PerceptionError` here, at start-up.  Relative weights paths
resolve against the folder of the profile file.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from companion.perception.errors import PerceptionError

__all__ = ["build_perception", "PerceptionError", "resolve_weights_path"]

log = logging.getLogger(__name__)


def resolve_weights_path(profile) -> Path:
    """The configured weights file as an absolute path (relative = against the profile's folder)."""
    p = profile.perception
    if not p.weights_path:
        raise PerceptionError(f"perception.backend = {p.backend!r} needs perception.weights_path")
    path = Path(os.path.expanduser(p.weights_path))
    if not path.is_absolute():
        base = Path(profile.source_path).resolve().parent if profile.source_path else Path.cwd()
        path = base / path
    if not path.is_file():
        raise PerceptionError(f"perception.weights_path: {path} does not exist or is not a file")
    return path


def build_perception(profile):
    """The profile's perception backend, ready to ``process()`` frames (PerceptionError if it cannot be)."""
    p = profile.perception
    if p.backend == "oracle":
        from companion.perception.oracle import OraclePerception

        return OraclePerception(noise_px=p.oracle_noise_px)
    from companion.perception.base import DetectorPerception
    from companion.runtime import configure_runtime

    configure_runtime(int(p.threads))  # allocator, torch / OpenCV threads (companion/runtime.py)
    if p.backend == "embedded":
        from companion.perception.embedded import EmbeddedDetector

        weights = str(resolve_weights_path(profile)) if p.weights_path else None
        det = EmbeddedDetector(feature_input_wh=(p.feature_input_width_px, p.feature_input_height_px),
                               proposal_long_side_px=p.proposal_long_side_px,
                               device=p.device, weights_path=weights, masked_crop=p.masked_crop,
                               masked_crop_margin_px=p.masked_crop_margin_px,
                               full_search_every=p.full_search_every, live_region=p.live_region,
                               threads=p.threads)
    elif p.backend == "fastsam":
        path = resolve_weights_path(profile)
        from companion.perception.fastsam import FastSamDetector

        det = FastSamDetector.from_checkpoint(path, size=p.model_size,
                                              input_wh=(p.input_width_px, p.input_height_px), device=p.device,
                                              score_threshold=p.score_threshold, iou_threshold=p.nms_iou_threshold,
                                              max_detections=p.max_detections)
    elif p.backend == "onnx":
        path = resolve_weights_path(profile)
        from companion.perception.onnx_backend import OnnxDetector

        det = OnnxDetector(path, device=p.device, score_threshold=p.score_threshold,
                           iou_threshold=p.nms_iou_threshold, max_detections=p.max_detections)
    else:  # pydantic's Literal already refuses this
        raise PerceptionError(f"unknown perception backend {p.backend!r}")
    log.info("perception backend %s ready", det.name)
    return DetectorPerception(det, max_detections=p.max_detections, masked_refeed=p.masked_refeed)
