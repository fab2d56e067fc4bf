"""A recording wrapper around the tracker: every call, with its inputs and its result, in call order.

``RecordingTracker(tracker, recorder)`` is a :class:`~companion.protocols.TargetTracker` that
delegates to ``tracker`` and, before returning, hands the recorder one ``trk`` event per call::

    {"k":"trk","op":"predict","t","gyro":[p,q,r]|null, "out":{"state","box","seq"}}
    {"k":"trk","op":"update","seq","t","img":bool, "out":{...}}
    {"k":"trk","op":"select_point","seq","t","x","y","img":bool, "out":{...}}
    {"k":"trk","op":"select_box","seq"|null,"box":[x,y,w,h],"img":bool, "out":{...}}
    {"k":"trk","op":"mask","box":[x,y,w,h]|null}      {"k":"trk","op":"release"}

The app calls its tracker from two threads behind one lock, so the order of these events is the
order of the calls; `companion replay` re-issues exactly this sequence on a fresh tracker (with
re-computed detections), which is what makes a replay reproduce the live boxes.  The cost per
call is building a small dict and a queue put.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.messages import Detections, TargetEstimate


def _out(e: TargetEstimate) -> dict[str, Any]:
    from companion.operator.recorder import _f

    return {"state": e.state.value, "box": _f(e.box_xywh_px), "seq": int(e.frame_seq), "t": e.t_s}


class RecordingTracker:
    def __init__(self, tracker, recorder):
        self.inner = tracker
        self.recorder = recorder

    def __getattr__(self, name: str):  # cfg, state, ... of the wrapped tracker
        return getattr(self.inner, name)

    def _rec(self, ev: dict) -> None:
        self.recorder.on_tracker_call(ev)

    @staticmethod
    def _kw(image_bgr) -> dict:
        return {} if image_bgr is None else {"image_bgr": image_bgr}

    def select_point(self, detections: Detections, x_px: float, y_px: float, image_bgr=None) -> TargetEstimate:
        est = self.inner.select_point(detections, x_px, y_px, **self._kw(image_bgr))
        self._rec({"k": "trk", "op": "select_point", "seq": int(detections.frame_seq), "t": detections.t_s,
                   "x": float(x_px), "y": float(y_px), "img": image_bgr is not None, "out": _out(est)})
        return est

    def select_box(self, box_xywh_px: np.ndarray, detections: Detections | None = None, image_bgr=None) -> TargetEstimate:
        est = self.inner.select_box(box_xywh_px, detections, **self._kw(image_bgr))
        from companion.operator.recorder import _f

        self._rec({"k": "trk", "op": "select_box", "seq": None if detections is None else int(detections.frame_seq),
                   "box": _f(np.asarray(box_xywh_px, float).reshape(-1)), "img": image_bgr is not None, "out": _out(est)})
        return est

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        est = self.inner.predict(t_s, gyro_frd_radps)
        g = None if gyro_frd_radps is None else [float(v) for v in np.asarray(gyro_frd_radps).reshape(-1)]
        self._rec({"k": "trk", "op": "predict", "t": float(t_s), "gyro": g, "out": _out(est)})
        return est

    def update(self, detections: Detections, image_bgr=None) -> TargetEstimate:
        est = self.inner.update(detections, **self._kw(image_bgr))
        self._rec({"k": "trk", "op": "update", "seq": int(detections.frame_seq), "t": detections.t_s,
                   "img": image_bgr is not None, "out": _out(est)})
        return est

    def mask_box(self) -> np.ndarray | None:
        m = self.inner.mask_box()
        from companion.operator.recorder import _f

        self._rec({"k": "trk", "op": "mask", "box": None if m is None else _f(np.asarray(m, float))})
        return m

    def release(self) -> None:
        self.inner.release()
        self._rec({"k": "trk", "op": "release"})
