"""The embedded default detector: OpenCV proposals + ImageNet EfficientNet-Lite0 feature maps.

Weight-free to install (the backbone's state_dict ships in a PyPI wheel).  Boxes and scores come
from :mod:`companion.perception.proposals` (at ``proposal_long_side_px``), the feature maps at
strides 4 / 8 / 16 / 32 from the backbone run on the whole batch (live frame + masked copy) resized
to ``feature_input`` (shipped profiles: 320x192; boxes do not depend on it, and the appearance
pick rate on the real sequences was the same as at 480x272, see tools/appearance_embedded.py).  The proposals of the live
frame run in a worker thread WHILE the backbone runs (OpenCV, ONNX Runtime and torch release the GIL), so
on two cores the frame costs about max(proposals, backbone) instead of their sum.

The tracking path (a mask box given: :meth:`EmbeddedDetector.detect_masked`), cheap without changing
what the tracker receives:

* masked re-feed as a CROP (``masked_crop``): the masked copy is the neutral fill outside the mask
  box, so only box + ``masked_crop_margin_px`` network pixels go through the backbone, cut from the
  SAME resized frame, in the SAME call, at the same scale, right after the live frame's pass (both
  passes in the calling thread while the worker thread runs the proposals, the longer part); its origin is on the stride-32 grid (both grids coincide) and its sides inside the input
  are padded by replication at every layer (continuing the flat fill).  The paper's "same batch"
  property -- this frame's target feature with no extra latency -- is kept; when the crop is the
  whole input it is literally stacked into the live frame's batch tensor.
* between full-frame searches (every ``full_search_every``-th frame with a prior, or when the
  call asks for one: ``full_search``, the tracker's re-detection hint) proposals cover only the gate's region
  (``ProposalGenerator.propose_prioritised(full=False)``); without a prior every frame is a full search.
* ``live_region`` (profile default on): on those frames the live backbone pass also covers only that
  region + 32 px; every returned box lies inside it.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

import cv2
import numpy as np
import torch

from companion.perception.base import FeatureMaps, RawDetections, torch_device
from companion.perception.effnet_lite import fold_batchnorm, load_efficientnet_lite0
from companion.perception.errors import PerceptionError
from companion.perception.proposals import ProposalGenerator


class EmbeddedDetector:
    name = "embedded"
    mask_fill_bgr = (128, 128, 128)  # -> 0 after (x/255 - 0.5)/0.5: no signal

    def __init__(self, feature_input_wh: tuple[int, int] = (480, 272), proposal_long_side_px: int = 480,
                 device: str = "cpu", weights_path: str | None = None, parallel: bool = True,
                 window_factor: float = 4.0, masked_crop: bool = True, masked_crop_margin_px: int = 64,
                 full_search_every: int = 1, masked_crop_replicate: bool = True, live_region: bool = False,
                 live_region_margin_px: int = 32, backbone_runtime: str = "auto", threads: int = 1):
        """``backbone_runtime``: "onnxruntime" (the same network as an ONNX graph, see
        :mod:`.effnet_ort`; CPU only), "torch" (the reference), "auto" (onnxruntime on the CPU when
        the ``[onnx]`` extra is installed, else torch).  ``threads``: ONNX Runtime's intra-op threads."""
        self.feature_input_wh = (int(feature_input_wh[0]), int(feature_input_wh[1]))
        if min(self.feature_input_wh) < 32:
            raise PerceptionError(f"feature input {self.feature_input_wh} too small (>= 32 px per side)")
        self.device = torch_device(device)
        net = fold_batchnorm(load_efficientnet_lite0(weights_path))
        with torch.no_grad():  # BGR input: the stem's input channels reversed (exact; no per-frame flip)
            net._conv_stem.weight.data = net._conv_stem.weight.data.flip(1).contiguous()
        self.channels_last = self.device.type == "cpu"
        if self.channels_last:
            net = net.to(memory_format=torch.channels_last)
        self.net = net.to(self.device)
        self._ort = None
        if backbone_runtime not in ("auto", "onnxruntime", "torch"):
            raise PerceptionError(f"backbone runtime {backbone_runtime!r}: expected auto, onnxruntime or torch")
        if backbone_runtime != "torch" and self.device.type == "cpu":
            try:
                from companion.perception.effnet_ort import shared_backbone

                self._ort = shared_backbone(net, (weights_path, threads))
            except ImportError as e:
                if backbone_runtime == "onnxruntime":
                    raise PerceptionError(f"backbone runtime onnxruntime needs the [onnx] extra: {e}") from e
        elif backbone_runtime == "onnxruntime":
            raise PerceptionError(f"backbone runtime onnxruntime runs on the CPU only (device {device!r})")
        self.backbone_runtime = "onnxruntime" if self._ort is not None else "torch"
        self.proposal_long_side_px = int(proposal_long_side_px)
        self.window_factor = float(window_factor)
        self._local = threading.local()  # one ProposalGenerator per thread
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="proposals") if parallel else None
        self.masked_crop = bool(masked_crop)
        self.masked_crop_margin_px = int(masked_crop_margin_px)
        self.masked_crop_replicate = bool(masked_crop_replicate)
        # opt-in: on gate-region frames the live backbone pass covers only that region (+ margin)
        self.live_region = bool(live_region)
        self.live_region_margin_px = int(live_region_margin_px)
        self.full_search_every = max(int(full_search_every), 1)
        self._since_full = 10 ** 9  # the first frame with a prior is a full search
        self._full_lock = threading.Lock()
        # wall seconds of the last detect_masked() by stage (proposals and the two backbone passes
        # overlap: they run in two threads); read by DetectorPerception / companion bench
        self.last_stages: dict[str, float] = {}

    @staticmethod
    def _timed(stages: dict, key: str, fn, *args):
        """``fn(*args)``, its wall seconds in ``stages[key]`` and its thread CPU seconds in
        ``stages[key - "_s" + "_cpu_s"]`` (the work itself, whatever the machine's load)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            return fn(*args)
        finally:
            stages[key] = time.perf_counter() - t0
            stages[key[:-2] + "_cpu_s"] = time.thread_time() - c0

    def _take_full(self, has_prior: bool, requested: bool = False) -> bool:
        """Whether this frame's proposals search the whole frame (and count it).  A frame without
        a prior (no target) restarts the count: the next target's first frame with a prior is a
        full search, as the first target's is -- not wherever the previous target's count stood
        (that made a target's proposals, and an eval sequence's result, depend on how many frames
        the targets before it had)."""
        with self._full_lock:
            full = (not has_prior or requested or self.full_search_every <= 1
                    or self._since_full + 1 >= self.full_search_every)
            if has_prior:
                self._since_full = 0 if full else self._since_full + 1
            else:
                self._since_full = 10 ** 9
            return full

    def _gen(self) -> ProposalGenerator:
        g = getattr(self._local, "gen", None)
        if g is None:
            g = self._local.gen = ProposalGenerator(self.proposal_long_side_px, self.window_factor)
        return g

    def _propose(self, img: np.ndarray, prior: np.ndarray | None, full: bool = True):
        return self._gen().propose_prioritised(img, prior, full=full)

    def _small(self, im: np.ndarray) -> np.ndarray:
        w, h = self.feature_input_wh
        H, W = im.shape[:2]
        return cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) if (W, H) != (w, h) else im

    def _forward(self, batch: np.ndarray, replicate: tuple[bool, bool, bool, bool] | None = None) -> list[torch.Tensor]:
        """(B, h, w, 3) uint8 BGR -> the four maps (B, C, h_s, w_s).  The NHWC array viewed as NCHW is
        already channels_last; the stem takes BGR, so no flip or layout copy is made."""
        if self._ort is not None:
            return [torch.from_numpy(m) for m in self._ort.feature_maps(batch, replicate)]
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(batch)).to(self.device).permute(0, 3, 1, 2)
            x = x.float().mul_(1.0 / 127.5).sub_(1.0)  # (x/255 - 0.5)/0.5
            if self.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            else:
                x = x.contiguous()
            return [m.contiguous() for m in self.net.feature_maps(x, replicate)]

    def maps_for(self, images: Sequence[np.ndarray]) -> list[FeatureMaps]:
        """The backbone's feature maps for a batch of same-size BGR images (one forward pass)."""
        w, h = self.feature_input_wh
        H, W = images[0].shape[:2]
        maps = self._forward(np.stack([self._small(im) for im in images]))
        scale = (w / W, h / H)
        return [FeatureMaps(maps=[m[i] for m in maps], scale_xy=scale) for i in range(len(images))]

    def masked_crop_of(self, small: np.ndarray, box_xywh_px: np.ndarray, size_wh: tuple[int, int]):
        """The target-masked network input cropped to the box + margin: (crop uint8, (x0, y0) origin in
        network pixels).  ``small`` is the frame resized to ``feature_input``; the origin lies on the
        stride-32 grid, so the crop's cells are the live input's cells."""
        w, h = self.feature_input_wh
        W, H = size_wh
        sx, sy = w / W, h / H
        x, y, bw, bh = (float(v) for v in box_xywh_px)
        bx0, by0 = max(int(np.floor(x * sx)), 0), max(int(np.floor(y * sy)), 0)
        bx1, by1 = min(int(np.ceil((x + bw) * sx)), w), min(int(np.ceil((y + bh) * sy)), h)
        m, g = self.masked_crop_margin_px, 32
        cx0, cy0 = max((bx0 - m) // g * g, 0), max((by0 - m) // g * g, 0)
        cx1, cy1 = min(-(-(bx1 + m) // g) * g, w), min(-(-(by1 + m) // g) * g, h)
        crop = np.empty((cy1 - cy0, cx1 - cx0, 3), np.uint8)
        crop[...] = np.asarray(self.mask_fill_bgr, np.uint8)
        crop[by0 - cy0:by1 - cy0, bx0 - cx0:bx1 - cx0] = small[by0:by1, bx0:bx1]
        return crop, (cx0, cy0)

    def live_region_of(self, small: np.ndarray, prior_box_xywh_px: np.ndarray, size_wh: tuple[int, int]):
        """The live input cut to the gate-region proposals' area + ``live_region_margin_px`` (on the
        stride-32 grid): every box of a gate-region frame lies inside it.  (crop, (x0, y0))."""
        from companion.perception.proposals import REGION_FACTOR

        w, h = self.feature_input_wh
        W, H = size_wh
        sx, sy = w / W, h / H
        x, y, bw, bh = (float(v) for v in prior_box_xywh_px)
        cx, cy, hw, hh = x + bw / 2, y + bh / 2, REGION_FACTOR * max(bw, 1.0) / 2, REGION_FACTOR * max(bh, 1.0) / 2
        m, g = self.live_region_margin_px, 32
        x0 = max(int(np.floor((cx - hw) * sx)) - m, 0) // g * g
        y0 = max(int(np.floor((cy - hh) * sy)) - m, 0) // g * g
        x1 = min(-(-(int(np.ceil((cx + hw) * sx)) + m) // g) * g, w)
        y1 = min(-(-(int(np.ceil((cy + hh) * sy)) + m) // g) * g, h)
        if x1 - x0 < g or y1 - y0 < g or (x1 - x0) * (y1 - y0) >= 0.8 * w * h:
            return small, (0, 0)
        return np.ascontiguousarray(small[y0:y1, x0:x1]), (x0, y0)

    def crop_replicate_sides(self, crop: np.ndarray, origin: tuple[int, int]):
        """(left, right, top, bottom): the crop's sides inside the input continue the flat fill
        (replicate padding); the input's own borders pad with zeros like the live frame's."""
        if not self.masked_crop_replicate:
            return None
        w, h = self.feature_input_wh
        ch, cw = crop.shape[:2]
        return (origin[0] > 0, origin[0] + cw < w, origin[1] > 0, origin[1] + ch < h)

    def detect_masked(self, image: np.ndarray, mask_box_xywh_px: np.ndarray,
                      prior_box_xywh_px: np.ndarray | None = None, full_search: bool = False) -> RawDetections:
        """The tracking path: one frame's boxes and maps plus ``target_maps``, the maps of its
        target-masked copy (cropped to the box + margin, see the module docstring), from one call.
        ``mask_box_xywh_px`` must already be clipped to the image."""
        t0 = time.perf_counter()
        st: dict[str, float] = {}
        H, W = image.shape[:2]
        w, h = self.feature_input_wh
        full = self._take_full(prior_box_xywh_px is not None, full_search)
        prop = (self._pool.submit(self._timed, st, "proposals_s", self._propose, image, prior_box_xywh_px, full)
                if self._pool is not None else None)
        small = self._small(image)
        crop, (cx0, cy0) = self.masked_crop_of(small, mask_box_xywh_px, (W, H))
        scale = (w / W, h / H)
        live, (lx0, ly0) = small, (0, 0)
        if self.live_region and not full and prior_box_xywh_px is not None:
            live, (lx0, ly0) = self.live_region_of(small, prior_box_xywh_px, (W, H))
        if crop.shape[:2] == small.shape[:2] and live is small:  # the crop is the whole input: one batch
            maps = self._timed(st, "backbone_live_s", self._forward, np.stack([small, crop]))
            live_maps, tmaps = [m[0] for m in maps], [m[1] for m in maps]
        else:  # both passes here, one after the other: the worker thread has the proposals
            rep = self.crop_replicate_sides(crop, (cx0, cy0))
            live_maps = [m[0] for m in self._timed(st, "backbone_live_s", self._forward, live[None])]
            tmaps = [m[0] for m in self._timed(st, "backbone_crop_s", self._forward, crop[None], rep)]
        b, s, p = (prop.result() if prop is not None
                   else self._timed(st, "proposals_s", self._propose, image, prior_box_xywh_px, full))
        st["detect_s"] = time.perf_counter() - t0
        st["full_search"] = float(full)
        self.last_stages = st
        return RawDetections(boxes_xywh_px=b, scores=s, priority=p,
                             maps=FeatureMaps(maps=live_maps, scale_xy=scale, offset_xy=(-float(lx0), -float(ly0))),
                             target_maps=FeatureMaps(maps=tmaps, scale_xy=scale, offset_xy=(-float(cx0), -float(cy0))))

    def detect(self, images: Sequence[np.ndarray], prior_box_xywh_px: np.ndarray | None = None,
               need_boxes: Sequence[bool] | None = None, full_search: bool = False) -> list[RawDetections]:
        if not images:
            return []
        t0 = time.perf_counter()
        need = list(need_boxes) if need_boxes is not None else [True] * len(images)
        priors = [prior_box_xywh_px if i == 0 else None for i in range(len(images))]
        fulls = [self._take_full(priors[i] is not None, full_search and i == 0) if need[i] else True
                 for i in range(len(images))]
        futures = {}
        for i, im in enumerate(images):
            if need[i] and self._pool is not None:
                futures[i] = self._pool.submit(self._propose, im, priors[i], fulls[i])
        fms = self.maps_for(images)
        out = []
        for i, im in enumerate(images):
            if not need[i]:
                b, s, p = np.zeros((0, 4), np.float32), np.zeros((0,), np.float32), None
            elif i in futures:
                b, s, p = futures[i].result()
            else:
                b, s, p = self._propose(im, priors[i], fulls[i])
            out.append(RawDetections(boxes_xywh_px=b, scores=s, maps=fms[i], priority=p))
        self.last_stages = {"detect_s": time.perf_counter() - t0}
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False)
