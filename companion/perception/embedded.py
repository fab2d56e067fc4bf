"""The embedded default detector: OpenCV proposals + ImageNet EfficientNet-Lite0 feature maps.

Weight-free to install (the backbone's state_dict ships in a PyPI wheel).  Boxes and scores come
from :mod:`companion.perception.proposals` (at ``proposal_long_side_px``), the feature maps at
strides 4 / 8 / 16 / 32 from the backbone run on the whole batch (live frame + masked copy) resized
to ``feature_input`` (shipped profiles: 320x192; boxes do not depend on it, and the appearance
pick rate on the real sequences was the same as at 480x272, see tools/appearance_embedded.py).  The proposals of the live
frame run in a worker thread WHILE the backbone runs (OpenCV and torch both release the GIL), so
on two cores the frame costs about max(proposals, backbone) instead of their sum.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import cv2
import numpy as np
import torch

from companion.perception.base import FeatureMaps, RawDetections
from companion.perception.effnet_lite import fold_batchnorm, load_efficientnet_lite0
from companion.perception.errors import PerceptionError
from companion.perception.proposals import ProposalGenerator


class EmbeddedDetector:
    name = "embedded"
    mask_fill_bgr = (128, 128, 128)  # -> 0 after (x/255 - 0.5)/0.5: no signal

    def __init__(self, feature_input_wh: tuple[int, int] = (480, 272), proposal_long_side_px: int = 480,
                 device: str = "cpu", weights_path: str | None = None, parallel: bool = True,
                 window_factor: float = 4.0):
        self.feature_input_wh = (int(feature_input_wh[0]), int(feature_input_wh[1]))
        if min(self.feature_input_wh) < 32:
            raise PerceptionError(f"feature input {self.feature_input_wh} too small (>= 32 px per side)")
        try:
            self.device = torch.device(device)
        except RuntimeError as e:
            raise PerceptionError(f"device {device!r}: {e}") from e
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise PerceptionError(f"device {device!r} asked for but CUDA is not available")
        net = fold_batchnorm(load_efficientnet_lite0(weights_path))
        self.channels_last = self.device.type == "cpu"
        if self.channels_last:
            net = net.to(memory_format=torch.channels_last)
        self.net = net.to(self.device)
        self.proposal_long_side_px = int(proposal_long_side_px)
        self.window_factor = float(window_factor)
        self._local = threading.local()  # one ProposalGenerator per thread
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="proposals") if parallel else None
        self._mean = torch.tensor([0.5, 0.5, 0.5], device=self.device).view(1, 3, 1, 1)

    def _gen(self) -> ProposalGenerator:
        g = getattr(self._local, "gen", None)
        if g is None:
            g = self._local.gen = ProposalGenerator(self.proposal_long_side_px, self.window_factor)
        return g

    def _propose(self, img: np.ndarray, prior: np.ndarray | None):
        return self._gen().propose_prioritised(img, prior)

    def maps_for(self, images: Sequence[np.ndarray]) -> list[FeatureMaps]:
        """The backbone's feature maps for a batch of same-size BGR images (one forward pass)."""
        w, h = self.feature_input_wh
        H, W = images[0].shape[:2]
        batch = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) if (W, H) != (w, h) else im
                          for im in images])
        with torch.inference_mode():
            x = torch.from_numpy(batch).to(self.device).permute(0, 3, 1, 2).flip(1)  # BGR -> RGB, NCHW view
            x = x.float().div_(127.5).sub_(1.0)  # (x/255 - 0.5)/0.5
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            maps = self.net.feature_maps(x)
            maps = [m.contiguous() for m in maps]
        scale = (w / W, h / H)
        return [FeatureMaps(maps=[m[i] for m in maps], scale_xy=scale) for i in range(len(images))]

    def detect(self, images: Sequence[np.ndarray], prior_box_xywh_px: np.ndarray | None = None,
               need_boxes: Sequence[bool] | None = None) -> list[RawDetections]:
        if not images:
            return []
        need = list(need_boxes) if need_boxes is not None else [True] * len(images)
        priors = [prior_box_xywh_px if i == 0 else None for i in range(len(images))]
        futures = {}
        for i, im in enumerate(images):
            if need[i] and self._pool is not None:
                futures[i] = self._pool.submit(self._propose, im, priors[i])
        fms = self.maps_for(images)
        out = []
        for i, im in enumerate(images):
            if not need[i]:
                b, s, p = np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), None
            elif i in futures:
                b, s, p = futures[i].result()
            else:
                b, s, p = self._propose(im, priors[i])
            out.append(RawDetections(boxes_xywh_px=b, scores=s, maps=fms[i], priority=p))
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
