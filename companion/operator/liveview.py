"""The live view's picture: the newest frame annotated and JPEG-encoded in a worker thread.

:class:`LiveView` is an :class:`~companion.protocols.AppObserver`.  Its ``on_*`` methods only store
references to the newest messages (a few attribute writes under a lock: they never block the app's
loop).  A daemon thread draws the annotations — every detection box in white, the tracker's target
box in red (solid while tracking, thin while coasting, none when lost / idle), a status line — and
encodes a JPEG at most ``max_fps`` times a second, and only while someone watches, at nice +10
so that on a busy CPU the control loop runs first.  The newest JPEG
replaces the previous one; a slow viewer simply misses frames, nothing queues.

Boxes are ``_xywh_px`` in pixels of the full camera frame (messages.py); the JPEG keeps the frame's
size, so a click's pixel on the JPEG is a frame pixel.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import numpy as np

from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate, TrackState

WHITE = (255, 255, 255)
RED = (0, 0, 255)  # BGR


def lower_thread_priority(nice: int = 10) -> None:
    """Make the calling thread yield the CPU to the app's control loop (Linux threads have their
    own nice value); a no-op where that is not possible."""
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):
        pass


def annotate(image_bgr: np.ndarray, detections: Detections | None, estimate: TargetEstimate | None,
             status: str = "") -> np.ndarray:
    """A copy of ``image_bgr`` with detections (white), the target (red) and a status line."""
    import cv2

    img = np.ascontiguousarray(image_bgr).copy()
    if detections is not None and len(detections):
        for x, y, w, h in np.asarray(detections.boxes_xywh_px, dtype=float)[:300]:
            if np.all(np.isfinite((x, y, w, h))):
                cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), WHITE, 1)
    if estimate is not None and estimate.state in (TrackState.TRACKING, TrackState.COASTING):
        x, y, w, h = (float(v) for v in estimate.box_xywh_px)
        if np.all(np.isfinite((x, y, w, h))):
            thick = 3 if estimate.state == TrackState.TRACKING else 1
            cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), RED, thick)
            cv2.putText(img, estimate.state.value, (int(x), max(12, int(y) - 6)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, RED, 1, cv2.LINE_AA)
    if status:
        (tw, th), _ = cv2.getTextSize(status, cv2.FONT_HERSHEY_SIMPLEX, 0.55, 1)
        cv2.rectangle(img, (0, 0), (tw + 16, th + 14), (0, 0, 0), -1)
        cv2.putText(img, status, (8, th + 6), cv2.FONT_HERSHEY_SIMPLEX, 0.55, WHITE, 1, cv2.LINE_AA)
    return img


class LiveView:
    """Observer + encoder thread.  ``wait_jpeg`` is the asyncio side (one call per viewer frame)."""

    def __init__(self, max_fps: float = 10.0, jpeg_quality: int = 70):
        self.max_fps = float(max_fps)
        self.jpeg_quality = int(jpeg_quality)
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._det_frame: Frame | None = None
        self._dets: Detections | None = None
        self._est: TargetEstimate | None = None
        self.flight_state = ""
        self.flight_reason = ""
        self.frames_seen = 0
        self.encoded = 0
        self.last_command: AttitudeThrust | None = None
        self._jpeg: bytes | None = None
        self._jpeg_seq = 0
        self._drawn_key: tuple | None = None
        self._viewers = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._new = None  # asyncio.Event of the current JPEG generation (loop side)

    # ------------------------------------------------------------------ AppObserver (never blocks)
    def on_frame(self, frame: Frame) -> None:
        with self._lock:
            self._frame = frame
            self.frames_seen += 1
        self._wake.set()

    def on_detections(self, frame: Frame, detections: Detections) -> None:
        with self._lock:
            self._det_frame, self._dets = frame, detections
        self._wake.set()

    def on_estimate(self, estimate: TargetEstimate) -> None:
        self._est = estimate  # one reference write; the drawing thread reads it once

    def on_imu(self, imu: ImuSample) -> None:
        pass

    def on_command(self, command: AttitudeThrust, sent_t_s: float) -> None:
        self.last_command = command

    def on_state(self, old: str, new: str, reason: str, t_s: float) -> None:
        self.flight_state, self.flight_reason = str(new), str(reason)

    # ------------------------------------------------------------------ queries
    @property
    def estimate(self) -> TargetEstimate | None:
        return self._est

    def frame_size_wh(self) -> tuple[int, int] | None:
        f = self._frame or self._det_frame
        return f.size_wh_px if f is not None else None

    # ------------------------------------------------------------------ encoder thread
    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop or asyncio.get_running_loop()
        self._new = asyncio.Event()
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="liveview-jpeg", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _snapshot(self) -> tuple[Frame | None, Detections | None]:
        with self._lock:
            frame, dframe, dets = self._frame, self._det_frame, self._dets
        # Draw on the frame the detections belong to, so boxes line up; fall back to the raw
        # frame while perception has produced nothing for the last few frames.
        if dframe is not None and (frame is None or dframe.seq >= frame.seq - 10):
            return dframe, dets
        return frame, None

    def _run(self) -> None:
        lower_thread_priority()
        import cv2

        period = 1.0 / self.max_fps
        last = 0.0
        while not self._stop.is_set():
            self._wake.wait(timeout=0.5)
            self._wake.clear()
            if self._stop.is_set():
                break
            if self._viewers <= 0:
                continue
            wait = last + period - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            frame, dets = self._snapshot()
            est = self._est
            if frame is None:
                continue
            key = (frame.seq, id(dets), id(est), self.flight_state)
            if key == self._drawn_key:
                continue
            state = est.state.value if est is not None else "idle"
            status = f"{self.flight_state or '-'} | target: {state} | frame {frame.seq}"
            try:
                img = annotate(frame.image_bgr, dets, est, status)
                ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), self.jpeg_quality])
            except Exception:  # a bad frame must not kill the view
                continue
            if not ok:
                continue
            last = time.monotonic()
            self._drawn_key = key
            self._publish(buf.tobytes())

    def _publish(self, jpeg: bytes) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return

        def swap() -> None:
            self._jpeg = jpeg
            self._jpeg_seq += 1
            self.encoded += 1
            ev, self._new = self._new, asyncio.Event()
            ev.set()

        try:
            loop.call_soon_threadsafe(swap)
        except RuntimeError:  # loop closed while shutting down
            pass

    # ------------------------------------------------------------------ asyncio side
    def add_viewer(self) -> None:
        self._viewers += 1
        self._drawn_key = None
        self._wake.set()

    def remove_viewer(self) -> None:
        self._viewers = max(0, self._viewers - 1)

    async def wait_jpeg(self, after_seq: int) -> tuple[bytes, int]:
        """The newest JPEG newer than ``after_seq`` (waits for the next one if needed)."""
        while self._jpeg is None or self._jpeg_seq <= after_seq:
            self._wake.set()
            await self._new.wait()
        return self._jpeg, self._jpeg_seq

    def _detection_boxes(self, n: int) -> list[list[float]]:
        d = self._dets
        if d is None or not len(d):
            return []
        return [[round(float(v), 1) for v in b] for b in np.asarray(d.boxes_xywh_px, float)[:n] if np.all(np.isfinite(b))]

    def latest_jpeg(self) -> bytes | None:
        return self._jpeg

    def status(self) -> dict[str, Any]:
        est = self._est
        return {
            "flight_state": self.flight_state,
            "flight_reason": self.flight_reason,
            "track_state": est.state.value if est is not None else "idle",
            "target_box_xywh_px": [float(v) for v in est.box_xywh_px] if est is not None and est.state != TrackState.IDLE else None,
            "detections_xywh_px": self._detection_boxes(50),
            "frames_seen": self.frames_seen,
            "frame_wh_px": list(self.frame_size_wh()) if self.frame_size_wh() else None,
            "viewers": self._viewers,
        }
