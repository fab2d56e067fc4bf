"""Peer trackers for ``companion eval``: OpenCV's CSRT, KCF, MIL, MedianFlow and NanoTrack.

Each adapter has ``init(image_bgr, box_xywh)`` and ``track(image_bgr) -> box | None`` (None = the
tracker reports failure).  Boxes are 0-based pixels (x, y, w, h); OpenCV wants an integer Rect,
so the start box is rounded.  CSRT, KCF and MedianFlow live in opencv-contrib (MedianFlow under
``cv2.legacy``); NanoTrack (``cv2.TrackerNano``) reads its two ONNX files from ``--nanotrack-dir``.
"""

from __future__ import annotations

import cv2
import numpy as np

PEERS = ("csrt", "kcf", "mil", "medianflow", "nanotrack")


class PeerUnavailable(RuntimeError):
    pass


def _factory(name: str, nanotrack_dir: str | None):
    if name == "csrt":
        f = getattr(cv2, "TrackerCSRT_create", None) or getattr(getattr(cv2, "legacy", None), "TrackerCSRT_create", None)
    elif name == "kcf":
        f = getattr(cv2, "TrackerKCF_create", None) or getattr(getattr(cv2, "legacy", None), "TrackerKCF_create", None)
    elif name == "mil":
        f = getattr(cv2, "TrackerMIL_create", None)
    elif name == "medianflow":
        f = getattr(getattr(cv2, "legacy", None), "TrackerMedianFlow_create", None) or getattr(cv2, "TrackerMedianFlow_create", None)
    elif name == "nanotrack":
        if not nanotrack_dir:
            raise PeerUnavailable("nanotrack needs --nanotrack-dir DIR with its two ONNX files")
        from companion.tracking.template import TemplateError, nanotrack_factory

        try:
            f = nanotrack_factory(nanotrack_dir)  # the same loader (and checks) as the template layer's
        except TemplateError as e:
            raise PeerUnavailable(str(e)) from None
    else:
        raise PeerUnavailable(f"unknown tracker {name!r} (known: companion, {', '.join(PEERS)})")
    if f is None:
        raise PeerUnavailable(f"{name}: not in this OpenCV build (install opencv-contrib-python-headless)")
    return f


class OpenCvPeer:
    def __init__(self, name: str, nanotrack_dir: str | None = None):
        self.name = name
        self._create = _factory(name, nanotrack_dir)
        self._t = None

    def init(self, image: np.ndarray, box_xywh: np.ndarray) -> np.ndarray:
        self._t = self._create()
        b = tuple(int(round(v)) for v in np.asarray(box_xywh, float))
        self._t.init(image, b)
        return np.asarray(box_xywh, float)

    def track(self, image: np.ndarray, t_s: float = 0.0) -> np.ndarray | None:
        ok, b = self._t.update(image)
        if not ok:
            return None
        return np.asarray(b, float).reshape(4)
