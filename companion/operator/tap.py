"""A recording wrapper around the tracker: every call, with its inputs and its result, in call order.

``RecordingTracker(tracker, recorder)`` is a :class:`~companion.protocols.TargetTracker` that
delegates to ``tracker`` and, before returning, hands the recorder one event per call (the
flight log's /companion/tracker_call channel)::

    {"op":"predict","t_s","gyro_frd_radps":[p,q,r]|null, "result":{"state","box_xywh_px","frame_seq","t_s"}}
    {"op":"update","frame_seq","t_s","image":bool, "result":{...}}
    {"op":"select_point","frame_seq","t_s","x_px","y_px","image":bool, "result":{...}}
    {"op":"select_box","frame_seq"|null,"box_xywh_px":[x,y,w,h],"image":bool, "result":{...}}
    {"op":"release"}

A ``start`` is recorded as ``select_point`` (a PointPrompt) or ``select_box`` (a BoxPrompt), the
names of the tracker face before ``start(image_bgr, detections, prompt)``, so that recordings old
and new read and replay alike; ``image`` says whether the call had the frame's image.

(Recordings before the detector's hints travelled in the estimate also hold
``{"op":"mask","box_xywh_px":...}`` events: the app asked the tracker for its mask box.)

The app calls its tracker from two threads (predict at IMU rate, update / select from the
perception worker), and the tracker's update does its pixel work with its state lock released, so
the order that matters is the order in which each call CHANGED the state.  A tracker with a
``call_hook`` attribute (companion.tracking.Tracker) calls it under its state lock at exactly that
instant, and the events are recorded from there; for any other tracker they are recorded after each
call returns.  `companion replay` re-issues exactly this sequence on a fresh tracker (with
re-computed detections), which is what makes a replay reproduce the live boxes.  The cost per
call is building a small dict and a queue put.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.io.flightlog import json_safe
from companion.messages import Detections, TargetEstimate, TrackerPrompt, start_call


def _out(e: TargetEstimate) -> dict[str, Any]:
    return {"state": e.state.value, "box_xywh_px": json_safe(e.box_xywh_px), "frame_seq": int(e.frame_seq), "t_s": e.t_s}


def call_event(op: str, est: TargetEstimate | None, **a) -> dict[str, Any]:
    """The recorded event of one tracker call (pure: what _on_call hands the recorder)."""
    if op == "predict":
        g = a["gyro_frd_radps"]
        g = None if g is None else [float(v) for v in np.asarray(g).reshape(-1)]
        return {"op": "predict", "t_s": float(a["t_s"]), "gyro_frd_radps": g, "result": _out(est)}
    if op in ("update", "select_point"):
        d = a["detections"]
        ev = {"op": op, "frame_seq": int(d.frame_seq), "t_s": d.t_s, "image": a["img"], "result": _out(est)}
        if op == "select_point":
            ev["x_px"], ev["y_px"] = float(a["x_px"]), float(a["y_px"])
        return ev
    if op == "select_box":
        d = a["detections"]
        return {"op": "select_box", "frame_seq": None if d is None else int(d.frame_seq),
                "box_xywh_px": json_safe(np.asarray(a["box_xywh_px"], float).reshape(-1)), "image": a["img"],
                "result": _out(est)}
    return {"op": op}


class RecordingTracker:
    def __init__(self, tracker, recorder):
        self.inner = tracker
        self.recorder = recorder
        self._hooked = hasattr(tracker, "call_hook")
        if self._hooked:
            tracker.call_hook = self._on_call

    def _on_call(self, op: str, est: TargetEstimate | None, **a) -> None:
        """Under the tracker's state lock, when the call takes effect."""
        self._rec(call_event(op, est, **a))

    def __getattr__(self, name: str):  # cfg, state, ... of the wrapped tracker
        return getattr(self.inner, name)

    def _rec(self, ev: dict) -> None:
        self.recorder.on_tracker_call(ev)

    def start(self, image_bgr, detections: Detections | None, prompt: TrackerPrompt) -> TargetEstimate:
        est = self.inner.start(image_bgr, detections, prompt)
        if not self._hooked:
            op, fields = start_call(prompt)
            self._on_call(op, est, detections=detections, img=image_bgr is not None, **fields)
        return est

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        est = self.inner.predict(t_s, gyro_frd_radps)
        if not self._hooked:
            self._on_call("predict", est, t_s=t_s, gyro_frd_radps=gyro_frd_radps)
        return est

    def update(self, image_bgr, detections: Detections) -> TargetEstimate:
        est = self.inner.update(image_bgr, detections)
        if not self._hooked:
            self._on_call("update", est, detections=detections, img=image_bgr is not None)
        return est

    def release(self) -> None:
        self.inner.release()
        if not self._hooked:
            self._on_call("release", None)
