"""A recording decorator over the tracker face: every call, with its inputs and its result.

``RecordingTracker(tracker, recorder)`` is a :class:`~companion.protocols.TargetTracker` that
delegates to ``tracker`` and, when each call returns, hands the recorder one event (the flight
log's /companion/tracker_call channel)::

    {"op":"predict","t_s","gyro_frd_radps":[p,q,r]|null, "result":{"state","box_xywh_px","frame_seq","t_s"}, "call_seq"}
    {"op":"update","frame_seq","t_s","image":bool, "result":{...}, "call_seq"}
    {"op":"select_point","frame_seq","t_s","x_px","y_px","image":bool, "result":{...}, "call_seq"}
    {"op":"select_box","frame_seq"|null,"box_xywh_px":[x,y,w,h],"image":bool, "result":{...}, "call_seq"}
    {"op":"release", "call_seq"}
    {"op":"prepare","t_s"}   (Tracker.prepare, the optional early pixel work; see RecordingTracker)

A ``start`` is recorded as ``select_point`` (a PointPrompt) or ``select_box`` (a BoxPrompt), the
names of the tracker face before ``start(image_bgr, detections, prompt)``, so that recordings old
and new read and replay alike; ``image`` says whether the call had the frame's image.

The app calls its tracker from two threads (predict at IMU rate, update / start from the
perception worker), and the tracker's update does its pixel work with its state lock released, so
the order that matters is the order in which each call CHANGED the state, which the order of the
returns need not be.  ``call_seq`` is that order: the tracker's own count, stamped on the estimate
each call returns (``TargetEstimate.call_seq``; absent for a tracker that does not count), and
:func:`call_schedule` puts the recorded calls back in it.  `companion replay` re-issues exactly
this sequence on a fresh tracker (with re-computed detections), which is what makes a replay
reproduce the live boxes.  The cost per call is building a small dict and a queue put.

Older recordings: format companion-flightlog/2 has no ``call_seq`` (its tracker called a hook
under its lock, so its events are already in that order) and may hold
``{"op":"mask","box_xywh_px":...}`` events (the app asked the tracker for its mask box).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from companion.io.flightlog import json_safe
from companion.messages import Detections, PointPrompt, TargetEstimate, TrackerPrompt


def _out(e: TargetEstimate) -> dict[str, Any]:
    return {"state": e.state.value, "box_xywh_px": json_safe(e.box_xywh_px), "frame_seq": int(e.frame_seq), "t_s": e.t_s}


def _event(op: str, est: TargetEstimate | None, a: dict) -> dict[str, Any]:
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


def start_call(prompt: TrackerPrompt) -> tuple[str, dict]:
    """How a ``start`` is recorded: the op name and prompt fields of the face before ``start``."""
    if isinstance(prompt, PointPrompt):
        return "select_point", {"x_px": prompt.x_px, "y_px": prompt.y_px}
    return "select_box", {"box_xywh_px": prompt.box_xywh_px}


def call_event(op: str, est: TargetEstimate | None, **a) -> dict[str, Any]:
    """The recorded event of one tracker call (pure), with the result's ``call_seq`` when counted."""
    ev = _event(op, est, a)
    seq = getattr(est, "call_seq", -1)
    if seq >= 0:
        ev["call_seq"] = int(seq)
    return ev


def call_schedule(events: list[dict]) -> dict[int, list[dict]]:
    """When a replay re-issues the recorded tracker calls (``k == "trk"`` among ``events``, the
    recording in its written order): {index in ``events``: the calls to issue once that event is
    read}.  With a ``call_seq`` on every call, in ``call_seq`` order, each as soon as it and every
    call before it have been read (so never before its own event: its frame's detections come
    earlier); a missing number (a dropped event) is not waited for.  Else each at its own event."""
    calls = [(i, ev) for i, ev in enumerate(events) if ev.get("k") == "trk" and ev.get("op") != "prepare"]
    if not calls or any(not isinstance(ev.get("call_seq"), int) for _, ev in calls):
        return {i: [ev] for i, ev in calls}
    out: dict[int, list[dict]] = {}
    read = -1
    for i, ev in sorted(calls, key=lambda c: (c[1]["call_seq"], c[0])):
        read = max(read, i)
        out.setdefault(read, []).append(ev)
    return out


class RecordingTracker:
    """The decorator: each call delegated, then recorded with its result (see the module docstring)."""

    def __init__(self, tracker, recorder):
        self.inner = tracker
        self.recorder = recorder
        if callable(getattr(tracker, "prepare", None)):  # the perception stage asks whether there is one
            self.prepare = self._prepare

    def __getattr__(self, name: str):  # cfg, state, prepare, close ... of the wrapped tracker
        return getattr(self.inner, name)

    def _rec(self, op: str, est: TargetEstimate | None, **a) -> None:
        self.recorder.on_tracker_call(call_event(op, est, **a))

    def start(self, image_bgr, detections: Detections | None, prompt: TrackerPrompt) -> TargetEstimate:
        est = self.inner.start(image_bgr, detections, prompt)
        op, fields = start_call(prompt)
        self._rec(op, est, detections=detections, img=image_bgr is not None, **fields)
        return est

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        est = self.inner.predict(t_s, gyro_frd_radps)
        self._rec("predict", est, t_s=t_s, gyro_frd_radps=gyro_frd_radps)
        return est

    def update(self, image_bgr, detections: Detections) -> TargetEstimate:
        est = self.inner.update(image_bgr, detections)
        self._rec("update", est, detections=detections, img=image_bgr is not None)
        return est

    def release(self) -> TargetEstimate | None:
        est = self.inner.release()
        self._rec("release", est)
        return est

    def _prepare(self, image_bgr, t_s: float) -> None:
        """Recorded (not re-issued): a prepared frame whose update never comes (its detection
        failed) has moved the template layer (CSRT's locate learns) unseen, and the replay, without
        that frame's image, can only count it (``prepared_not_updated``)."""
        self.inner.prepare(image_bgr, t_s)
        self.recorder.on_tracker_call({"op": "prepare", "t_s": float(t_s)})
