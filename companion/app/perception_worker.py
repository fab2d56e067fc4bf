"""The perception stage: newest frame -> detections -> the tracker, in three synchronous steps.

``capture(frame)`` (the frame is the app's newest; -> the detector's hints for it: the mask box for
the re-feed and ``full_search`` -- a coasting / lost target asks for a whole-frame search -- both
carried by the tracker's last estimate), ``detect(frame, hints)`` (``perception.process``; errors
counted, never raised) and ``deliver(frame, detections)`` (a pending point prompt ->
``tracker.start(image, detections, PointPrompt(x, y))``, else ``tracker.update(image, detections)``).  The real-time supervisor runs the three back to back in a worker thread
(:meth:`PerceptionStage.run_worker`, newest frame only, nothing blocks the control loop); the
lockstep simulator runs ``capture`` + ``detect`` at the camera instant and ``deliver`` after the
modelled perception latency.  The tracker sits behind the app's lock (or its own, see
:meth:`companion.app.flight.FlightApp.tracker_guard`).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from companion.messages import Detections, Frame, PointPrompt, TrackState

log = logging.getLogger("companion.app")


class Hints(NamedTuple):
    """What the detector is told about a frame: the box to mask in its re-feed, and whether its
    proposals search the whole frame (the tracker's re-detection hint, ``TargetEstimate.full_search``)."""

    mask_box_xywh_px: np.ndarray
    full_search: bool


def _image(frame: Frame | None):
    """The tracker's input from a frame: its image (None without a frame)."""
    return None if frame is None else frame.image_bgr


class PerceptionStage:
    def __init__(self, app):
        self.app = app  # a FlightApp: its tracker, perception, lock, counters, observers
        self._prep_pool = None  # one thread: the tracker's pixel work while the detector runs

    def _prepare(self, frame: Frame):
        """Start ``tracker.prepare(image, t_s)`` (its template layer's work, which does not need the
        detections) in a helper thread, so it overlaps ``perception.process`` on the same frame;
        -> the future, or None when the tracker has no such step."""
        prep = getattr(self.app.tracker, "prepare", None)
        if prep is None or frame is None:
            return None
        try:
            if self._prep_pool is None:
                self._prep_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker-pixels")
            return self._prep_pool.submit(prep, frame.image_bgr, frame.t_s)
        except RuntimeError:  # the interpreter is shutting down: update() does the work itself
            return None

    def capture(self, frame: Frame) -> Hints | None:
        """Take ``frame`` as the newest; -> the detector's hints for it (None: no target)."""
        app = self.app
        app.last_frame_t_s = app.clock.now()
        app.frame = frame
        app.counters.frames += 1
        app.notify("on_frame", frame)
        est = app.estimate  # the tracker's last (predict / update / select) result: the state now
        if app.perception is None or app.tracker is None or not app.selected or est is None:
            return None
        mask = est.mask_box_xywh_px
        return None if mask is None else Hints(np.array(mask, float), bool(est.full_search))

    def detect(self, frame: Frame, hints: Hints | None) -> Detections | None:
        app = self.app
        if app.perception is None:
            return None
        pixels = self._prepare(frame) if hints is not None else None
        try:
            mask, full = (None, False) if hints is None else hints
            return app.perception.process(frame, mask, full_search=full)
        except Exception as e:
            app.counters.perception_errors += 1
            if app.counters.perception_errors <= 3:
                log.error("perception failed on frame %d: %s", frame.seq, e)
            return None
        finally:
            if pixels is not None:
                try:
                    pixels.result()
                except Exception as e:  # update() redoes the work and reports it
                    log.debug("tracker prepare failed on frame %d: %s", frame.seq, e)

    def close(self) -> None:
        if self._prep_pool is not None:
            self._prep_pool.shutdown(wait=True)
            self._prep_pool = None
        close = getattr(self.app.tracker, "close", None)  # the tracker's own pixel thread (Tracker.prepare)
        if close is not None:
            close()

    def deliver(self, frame: Frame, dets: Detections) -> None:
        app = self.app
        trk = app.tracker
        app.detections = dets
        app.notify("on_detections", frame, dets)
        if trk is None:
            return
        est = None
        try:
            with app.tracker_lock:
                point, app.pending_point = app.pending_point, None
            with app.tracker_guard():
                if point is not None:
                    x, y = point
                    est = trk.start(_image(frame), dets, PointPrompt(x, y))
                    app.selected = est.state != TrackState.IDLE
                    log.info("target selected at (%.0f, %.0f): %s", x, y, est.state.value)
                elif app.selected:
                    est = trk.update(_image(frame), dets)
        except Exception as e:
            app.counters.tracker_errors += 1
            log.error("tracker update failed: %s", e)
        if est is not None:
            app.estimate = est  # its full_search hint goes with the next frame (capture)
            app.notify("on_estimate", est)

    def process(self, frame: Frame) -> None:
        """All three steps, now."""
        hints = self.capture(frame)
        dets = self.detect(frame, hints)
        if dets is not None:
            self.deliver(frame, dets)

    def run_worker(self, camera, stop) -> None:
        """The real-time worker thread: the camera's newest frame, until ``stop`` is set; then the
        tracker's pixel helper thread is joined (it holds at most the one frame being prepared)."""
        try:
            while not stop.is_set():
                frame = camera.latest()
                if frame is None:
                    stop.wait(0.002)
                    continue
                self.process(frame)
        finally:
            self.close()
