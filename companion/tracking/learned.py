"""Beyond the paper: the learned-online layer -- a DCF (``companion.tracking.dcf``) on the
EfficientNet-Lite0 features of a search window around the target.

The window is a square of side ``dcf_window_factor * sqrt(w h)`` centred on the prior box, resized
to ``SIDE_PX`` (so the filter works at a fixed scale relative to the target: the scale itself comes
from the box the tracker chooses, i.e. from the proposals); pixels outside the frame replicate its
border.  Features: the backbone's stride-8 map (40 channels) and its stride-16 map (112, upsampled
to the stride-8 grid), each divided by its mean cell norm so both layers weigh alike.

One backbone pass per frame: ``locate`` runs the filter on this frame's window and keeps its
spectrum; ``learn`` (the next frame, with the box the tracker chose) trains on that same spectrum
with the label moved to where that box lies in the window (no second pass).  The layer reports where the peak is and how sure it is (peak value and peak-to-sidelobe
ratio); the tracker scores the proposals by their IOU with the box at the peak.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from companion.tracking.dcf import CorrelationFilter, peak_subcell, psr

SIDE_PX = 192  # search window side at the network input (24 x 24 cells at stride 8)
STRIDE = 8
BLOCK_S8, BLOCK_S16 = 4, 10  # backbone blocks whose outputs are the stride-8 / stride-16 maps
SIGMA_TARGET = 0.1  # label std, in target sizes (KCF / ECO's output sigma factor)


@dataclass
class DcfResult:
    """One frame's filter output.  ``box``: the prior's size at the peak (px); ``peak``: r_max;
    ``psr``: peak-to-sidelobe ratio; the response map and the window's centre and cell size (px)."""

    box: np.ndarray
    peak: float
    psr: float
    response: np.ndarray
    centre_xy: tuple[float, float]
    cell_px: float


class _Backbone:
    """Lite0 up to stride 16, BGR uint8 windows -> (C, 24, 24) float32 features (one shared copy)."""

    _shared = None

    @classmethod
    def get(cls):
        if cls._shared is None:
            cls._shared = cls()
        return cls._shared

    def __init__(self):
        import torch

        from companion.perception.effnet_lite import fold_batchnorm, load_efficientnet_lite0

        net = fold_batchnorm(load_efficientnet_lite0())
        with torch.no_grad():  # BGR input: the stem's input channels reversed (as the embedded detector)
            net._conv_stem.weight.data = net._conv_stem.weight.data.flip(1).contiguous()
        self.net = net.to(memory_format=torch.channels_last)
        self.torch = torch
        self._ort = None  # the same network on ONNX Runtime (2.5-3x faster on these CPUs), when installed
        try:
            from companion.perception.effnet_ort import OrtBackbone

            self._ort = OrtBackbone(net, threads=1, out_blocks=(BLOCK_S8, BLOCK_S16), with_replicate=False)
        except ImportError:
            pass

    def _maps(self, windows_bgr: np.ndarray):
        """The stride-8 and stride-16 block outputs (torch tensors), torch being the reference."""
        torch = self.torch
        if self._ort is not None:
            return [torch.from_numpy(m) for m in self._ort.feature_maps(windows_bgr)]
        F = torch.nn.functional
        x = torch.from_numpy(np.ascontiguousarray(windows_bgr)).permute(0, 3, 1, 2)
        x = x.float().mul_(1.0 / 127.5).sub_(1.0).contiguous(memory_format=torch.channels_last)
        net = self.net
        x = F.relu6(net._bn0(net._conv_stem(x)))
        s8 = None
        for i, b in enumerate(net._blocks):
            x = b(x)
            if i == BLOCK_S8:
                s8 = x
            if i == BLOCK_S16:
                break
        return [s8, x]

    def features(self, windows_bgr: np.ndarray) -> np.ndarray:
        """(B, S, S, 3) uint8 -> (B, 152, S/8, S/8) float32."""
        torch = self.torch
        F = torch.nn.functional
        with torch.inference_mode():
            s8, x = self._maps(windows_bgr)
            s16 = F.interpolate(x, size=s8.shape[-2:], mode="bilinear", align_corners=False)
            out = []
            for m in (s8, s16):  # each layer to a mean cell norm of 1
                n = m.pow(2).sum(dim=1).sqrt().mean(dim=(1, 2)).clamp_min(1e-6)
                out.append(m / n[:, None, None, None])
            return torch.cat(out, dim=1).contiguous().numpy()


def window_warp(centre_xy, side_px: float, out_px: int = SIDE_PX) -> tuple[np.ndarray, int]:
    """(float32 2x3 image -> window matrix, interpolation) of :func:`window_of`: the window's pixels
    are a function of these two and the image only."""
    k = out_px / max(side_px, 1e-6)
    cx, cy = centre_xy
    M = np.array([[k, 0, out_px / 2 - k * cx], [0, k, out_px / 2 - k * cy]], np.float32)
    return M, (cv2.INTER_AREA if k < 1 else cv2.INTER_LINEAR)


def window_of(image_bgr: np.ndarray, centre_xy, side_px: float, out_px: int = SIDE_PX) -> np.ndarray:
    """The square window of side ``side_px`` centred at ``centre_xy`` resized to ``out_px``."""
    M, interp = window_warp(centre_xy, side_px, out_px)
    return cv2.warpAffine(image_bgr, M, (out_px, out_px), flags=interp, borderMode=cv2.BORDER_REPLICATE)


@dataclass
class DcfLook:
    """:meth:`DeepDcf.look`'s result: the filter's response to one window, not yet placed in the
    image.  ``key``: the window's warp and interpolation and the filter's identity and frame count
    -- a prior with the same key sees the same pixels through the same filter."""

    key: tuple
    zf: np.ndarray
    response: np.ndarray
    peak: tuple[float, float, float]
    psr: float


class DeepDcf:
    """``DeepDcf(window_factor, reg, eta)``: the layer above (``start`` / ``locate`` / ``learn``)."""

    def __init__(self, window_factor: float = 3.0, reg: float = 1e-2, eta: float = 0.02, backbone=None):
        self.window_factor = float(window_factor)
        self.reg = float(reg)
        self.eta = float(eta)
        self.backbone = backbone or _Backbone.get()
        self.cells = SIDE_PX // STRIDE
        self.filter: CorrelationFilter | None = None
        self._last = None  # (spectrum, centre_xy, cell_px) of the last window seen

    @property
    def ready(self) -> bool:
        return self.filter is not None and self.filter.ready

    def reset(self) -> None:
        self.filter = None
        self._last = None

    def _side(self, box) -> float:
        return self.window_factor * math.sqrt(max(box[2], 1.0) * max(box[3], 1.0))

    def _extract(self, image_bgr, centre_xy, side):
        win = window_of(image_bgr, centre_xy, side)
        return self.backbone.features(win[None])[0]

    def start(self, image_bgr, box) -> None:
        b = np.asarray(box, float)
        side = self._side(b)
        sigma = SIGMA_TARGET * math.sqrt(b[2] * b[3]) * SIDE_PX / side / STRIDE
        self.filter = CorrelationFilter((self.cells, self.cells), sigma, self.reg, self.eta)
        c = (b[0] + b[2] / 2, b[1] + b[3] / 2)
        x = self._extract(image_bgr, c, side)
        self.filter.learn(x)
        self._last = None

    def _window(self, prior_box):
        b = np.asarray(prior_box, float)
        side = self._side(b)
        c = (b[0] + b[2] / 2, b[1] + b[3] / 2)
        M, interp = window_warp(c, side)
        return b, side, c, (M.tobytes(), interp, id(self.filter), self.filter.frames)

    def look(self, image_bgr, prior_box) -> DcfLook:
        """The expensive half of :meth:`locate` (window, backbone, filter response), which changes
        no state: ``Tracker.prepare`` runs it while the detector runs, :meth:`place` finishes it."""
        _b, side, c, key = self._window(prior_box)
        r = self.filter.respond(self._extract(image_bgr, c, side))
        return DcfLook(key=key, zf=self.filter.last_zf, response=r, peak=peak_subcell(r), psr=psr(r))

    def place(self, look: DcfLook | None, prior_box) -> DcfResult | None:
        """:meth:`locate`'s result from ``look`` when ``prior_box`` gives the same window (``look.key``),
        else None: the box at the peak in ``prior_box``'s own centre and cell size, exactly what
        :meth:`locate` returns for it; keeps the window's spectrum for the next :meth:`learn`."""
        b, side, c, key = self._window(prior_box)
        if look is None or look.key != key:
            return None
        dy, dx, v = look.peak
        cell = side / self.cells
        nc = (c[0] + dx * cell, c[1] + dy * cell)
        self._last = (look.zf, c, cell)
        return DcfResult(box=np.array([nc[0] - b[2] / 2, nc[1] - b[3] / 2, b[2], b[3]]), peak=v, psr=look.psr,
                         response=look.response, centre_xy=c, cell_px=cell)

    def locate(self, image_bgr, prior_box) -> DcfResult:
        return self.place(self.look(image_bgr, prior_box), prior_box)

    def learn(self, box) -> None:
        """Train on the last located window with the label at ``box``'s centre (shifted label)."""
        if self._last is None or not self.ready:
            return
        zf, c, cell = self._last
        b = np.asarray(box, float)
        d = ((b[1] + b[3] / 2 - c[1]) / cell, (b[0] + b[2] / 2 - c[0]) / cell)
        self._last = None
        if abs(d[0]) > self.cells / 2 or abs(d[1]) > self.cells / 2:
            return  # the box is outside the window: nothing of it to learn from here
        self.filter.learn_spectrum(zf, d)
