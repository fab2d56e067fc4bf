"""The template layer's common parts (``companion.tracking.template``): the layer's interface and
fusion rule (:class:`_Layer`), the box helpers its backends share, and :class:`TemplateError`."""

from __future__ import annotations

import cv2
import numpy as np

from companion.tracking.scoring import iou_one_to_many


def _iou(a, b) -> float:
    if a is None or b is None:
        return 0.0
    return float(iou_one_to_many(a, np.asarray(b, float)[None])[0])


def _blend(a: np.ndarray, b: np.ndarray, w_a: float) -> np.ndarray:
    """Blend two boxes in centre / size form (w_a = weight of a)."""
    ca, cb = a[:2] + a[2:] / 2, b[:2] + b[2:] / 2
    c = w_a * ca + (1 - w_a) * cb
    s = w_a * a[2:] + (1 - w_a) * b[2:]
    return np.array([c[0] - s[0] / 2, c[1] - s[1] / 2, s[0], s[1]])


def _gray(image) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def _scaled(box, log_scale: float) -> np.ndarray:
    """``box`` scaled about its centre by ``exp(log_scale)``."""
    b = np.asarray(box, float)
    if log_scale == 0.0:
        return b.copy()
    size = b[2:] * float(np.exp(log_scale))
    c = b[:2] + b[2:] / 2
    return np.array([c[0] - size[0] / 2, c[1] - size[1] / 2, size[0], size[1]])


class TemplateError(Exception):
    """The template layer cannot be built (message says why): a start-up error, like PerceptionError."""


class _Layer:
    # a learned tracker leads the other layers while confident (Choice._learned_template_leads), and
    # the proposals measure its scale (NanoTemplate.fuse) rather than being completed to its box
    learned = False

    def __init__(self, cfg):
        self.cfg = cfg
        self.ready = False

    def fuse(self, chosen, tmpl_box, conf: float, tracking: bool, measured: bool = True):
        cfg = self.cfg
        ok_t = tmpl_box is not None and conf >= cfg.template_min_conf
        if chosen is not None:
            if ok_t and _iou(chosen, tmpl_box) >= cfg.template_fuse_min_iou:
                return _blend(np.asarray(chosen, float), np.asarray(tmpl_box, float), cfg.template_blend)
            return np.asarray(chosen, float)
        if ok_t and tracking and cfg.template_carry:
            return np.asarray(tmpl_box, float)
        return None
