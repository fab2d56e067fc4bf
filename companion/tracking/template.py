"""Beyond the paper: the pixel template layer that refines loose proposals.

The weight-free proposals are loose (system.md): even a perfect selector reaches a mean IoU of
about 0.67.  This layer keeps an online-learned model of the target's pixels and (a) adds
``lambda_template * conf * IOU(b_template, b_i)`` to every box's score, (b) refines the chosen box
by blending it with the template's estimate, and (c) carries the target through frames where no
proposal is acceptable (while TRACKING only; re-acquisition stays with appearance).

Backends (``tracker.template_backend``):
* ``ncc``: multi-scale normalised cross-correlation (``cv2.matchTemplate``) of a slowly updated
  template in a window around the last box (main OpenCV only);
* ``csrt``: OpenCV's discriminative correlation filter with channel and spatial reliability
  (opencv-contrib), re-initialised on the fused box when it disagrees with it (IOU below
  ``template_fuse_min_iou``), its box's scale found by a multi-scale NCC of a learned grey
  template at its centre (:class:`CsrtTemplate`);
* ``nanotrack``: bring-your-own learned layer -- OpenCV's ``TrackerNano`` (a Siamese tracker) with
  the user's NanoTrack V2 ONNX files in ``template_weights_dir``; same interface and re-init rule as
  ``csrt``, its confidence is the tracker's own classification score (``getTrackingScore``).
``build_template_layer`` returns None when the layer is off (``lambda_template == 0`` and
``template_carry`` off) or the backend is unavailable; it raises :class:`TemplateError` (at
start-up, never in flight) when ``nanotrack``'s folder is missing, holds no usable pair of ONNX files,
or the pair does not load and run in OpenCV.
"""

from __future__ import annotations

import cv2
import numpy as np

from companion.tracking.cv_trackers import CsrtTemplate, NanoTemplate, csrt_factory, nanotrack_factory
from companion.tracking.template_base import TemplateError, _gray, _Layer

# the backends and the start-up error, importable from the layer's own module
__all__ = ["CsrtTemplate", "NanoTemplate", "NccTemplate", "TemplateError", "build_template_layer", "nanotrack_factory"]


class NccTemplate(_Layer):
    SIDE = 32  # canonical template long side (px)
    SCALES = (0.92, 1.0, 1.08)

    def start(self, image, box):
        self._tmpl = None
        self._learn(image, np.asarray(box, float), 1.0)
        self.ready = self._tmpl is not None

    def _patch(self, gray, box, size_wh):
        x, y, w, h = box
        sx, sy = size_wh[0] / max(w, 1.0), size_wh[1] / max(h, 1.0)
        M = np.array([[sx, 0, -x * sx], [0, sy, -y * sy]], np.float32)
        return cv2.warpAffine(gray, M, size_wh, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32)

    def _learn(self, image, box, rate):
        if not np.all(np.isfinite(box)) or box[2] < 1 or box[3] < 1:
            return
        gray = _gray(image)
        if self._tmpl is None:
            k = self.SIDE / max(box[2], box[3])
            self._size = (max(4, int(round(box[2] * k))), max(4, int(round(box[3] * k))))
        p = self._patch(gray, box, self._size)
        self._tmpl = p if self._tmpl is None else (1 - rate) * self._tmpl + rate * p

    def locate(self, image, prior_box):
        b = np.asarray(prior_box, float)
        gray = _gray(image)
        best = (-2.0, None)
        tw, th = self._size
        for s in self.SCALES:
            w, h = b[2] * s, b[3] * s
            k = tw / max(w, 1.0)  # image -> template scale
            cx, cy = b[0] + b[2] / 2, b[1] + b[3] / 2
            R = self.cfg.template_search_factor
            win = np.array([cx - R * w / 2, cy - R * h / 2, R * w, R * h])
            size = (max(tw + 1, int(round(win[2] * k))), max(th + 1, int(round(win[3] * k))))
            search = self._patch(gray, win, size)
            r = cv2.matchTemplate(search, self._tmpl, cv2.TM_CCOEFF_NORMED)
            _, mv, _, ml = cv2.minMaxLoc(r)
            if mv > best[0]:
                kx, ky = win[2] / size[0], win[3] / size[1]
                best = (mv, np.array([win[0] + ml[0] * kx, win[1] + ml[1] * ky, w, h]))
        return best[1], float(max(best[0], 0.0))

    def learn(self, image, box):
        self._learn(image, np.asarray(box, float), self.cfg.template_learn_rate)


def build_template_layer(cfg):
    if getattr(cfg, "lambda_template", 0.0) <= 0 and not getattr(cfg, "template_carry", False):
        return None
    backend = getattr(cfg, "template_backend", "ncc")
    if backend == "off":
        return None
    if backend == "nanotrack":  # the user asked for their learned layer: no silent fallback
        return NanoTemplate(cfg, nanotrack_factory(getattr(cfg, "template_weights_dir", "")))
    if backend == "csrt":
        f = getattr(cv2, "TrackerCSRT_create", None) or getattr(getattr(cv2, "legacy", None), "TrackerCSRT_create", None)
        if f is None:
            backend = "ncc"  # main OpenCV has no CSRT: fall back rather than fail in flight
        else:
            return CsrtTemplate(cfg, csrt_factory(f, cfg))
    return NccTemplate(cfg)
