"""Camera sources behind one protocol (:class:`companion.protocols.CameraSource`).

``open_camera(source, cfg)``:
* ``/dev/videoN`` or ``N``: a V4L2 device (OpenCV), asked for ``cfg.width_px x height_px`` at
  ``cfg.rate_hz``;
* ``gst:<pipeline>``: a GStreamer pipeline ending in ``appsink`` (OpenCV built with GStreamer);
* a video file: decoded and played at ``cfg.rate_hz`` (its end = ``ended``);
* a folder of images: sorted by file name, played at ``cfg.rate_hz``; its end is a camera loss
  (``ended = True``).

(The simulator's camera is its own :class:`~companion.protocols.CameraSource`:
``companion run --camera sim://HOST:PORT`` opens it at the command line's level.)

Capture runs in its own thread and keeps the NEWEST frame only: a frame overwritten before anyone
took it counts in ``dropped``; an unreadable / corrupt image is skipped and counted in
``corrupt``; nothing here raises after ``start()``.  Frames are resized to the profile's size
(its intrinsics are for that size).  ``Frame.t_s`` is the app's clock (:mod:`companion.clock`,
monotonic) at capture; pacing sleeps on it.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import numpy as np

from companion.clock import MONOTONIC
from companion.messages import Frame

log = logging.getLogger("companion.camera")
IMAGE_EXT = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}


class CameraError(Exception):
    """The camera source cannot be opened (clear message, raised by :func:`open_camera`)."""


class ThreadedCamera:
    """Base: a capture thread filling a one-frame slot.  Subclasses implement ``_open`` / ``_grab``."""

    paced = False  # files / folders: pace at cfg.rate_hz; live devices pace themselves

    def __init__(self, cfg, name: str, clock=None):
        self.cfg = cfg
        self.name = name
        self.clock = clock or MONOTONIC
        self.ended = False
        self.dropped = 0
        self.corrupt = 0
        self.captured = 0
        self._seq = 0
        self._lock = threading.Lock()
        self._slot: Frame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._size = (int(cfg.width_px), int(cfg.height_px))
        self._warned_resize = False

    # protocol
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
            self._thread.start()

    def latest(self) -> Frame | None:
        with self._lock:
            f, self._slot = self._slot, None
        return f

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._release()

    # subclass hooks
    def _grab(self):
        """-> (image or None, end_of_stream: bool).  None without end = a bad frame."""
        raise NotImplementedError

    def _release(self) -> None:
        pass

    # internals
    def _publish(self, img: np.ndarray) -> None:
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        elif img.ndim != 3 or img.shape[2] not in (3, 4) or img.dtype != np.uint8:
            self.corrupt += 1
            return
        if img.shape[2] == 4:
            img = np.ascontiguousarray(img[:, :, :3])
        if (img.shape[1], img.shape[0]) != self._size:
            import cv2

            if not self._warned_resize:
                log.info("camera %s: %dx%d frames resized to the profile's %dx%d", self.name, img.shape[1],
                         img.shape[0], *self._size)
                self._warned_resize = True
            img = cv2.resize(img, self._size, interpolation=cv2.INTER_AREA)
        frame = Frame(t_s=self.clock.now(), seq=self._seq, image_bgr=img)
        self._seq += 1
        self.captured += 1
        with self._lock:
            if self._slot is not None:
                self.dropped += 1
            self._slot = frame

    def _run(self) -> None:
        period = 1.0 / float(self.cfg.rate_hz)
        now = self.clock.now
        t_next = now()
        bad_in_row = 0
        while not self._stop.is_set():
            try:
                img, end = self._grab()
            except Exception as e:  # a driver / decoder error is a bad frame, never a crash
                log.warning("camera %s: %s", self.name, e)
                img, end = None, False
            if end:
                break
            if img is None:
                self.corrupt += 1
                bad_in_row += 1
                if not self.paced and bad_in_row * 0.01 > self.cfg.stale_s:
                    log.error("camera %s: no readable frame for %.1f s: camera lost", self.name, self.cfg.stale_s)
                    break
                if not self.paced:
                    self._stop.wait(0.01)
                continue
            bad_in_row = 0
            if self.paced:
                d = t_next - now()
                if d > 0 and self._stop.wait(d):
                    break
                t_next = max(t_next + period, now() - period)
            self._publish(img)
        self.ended = True
        log.info("camera %s ended (%d frames, %d dropped, %d corrupt)", self.name, self.captured, self.dropped,
                 self.corrupt)


class ImageFolderCamera(ThreadedCamera):
    paced = True

    def __init__(self, folder: Path, cfg):
        super().__init__(cfg, f"folder:{folder.name}")
        self.files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT and p.is_file())
        if not self.files:
            raise CameraError(f"folder {folder} holds no images ({', '.join(sorted(IMAGE_EXT))})")
        self._i = 0

    def _grab(self):
        import cv2

        if self._i >= len(self.files):
            return None, True
        path = self.files[self._i]
        self._i += 1
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            log.warning("camera %s: unreadable image %s skipped", self.name, path.name)
        return img, False


class CaptureCamera(ThreadedCamera):
    """cv2.VideoCapture: V4L2 device, GStreamer pipeline or video file."""

    def __init__(self, cap, cfg, name: str, paced: bool):
        super().__init__(cfg, name)
        self.cap = cap
        self.paced = paced
        self._cap_lock = threading.Lock()

    def _grab(self):
        with self._cap_lock:
            if self.cap is None:
                return None, True
            ok, img = self.cap.read()
        if not ok:
            # a file ends; a live source that stops delivering is a loss after cfg.stale_s
            return None, self.paced
        return img, False

    def _release(self) -> None:
        with self._cap_lock:
            if self.cap is not None:
                self.cap.release()
                self.cap = None


def open_camera(source: str, cfg):
    """A started-on-demand CameraSource for ``source`` (see the module doc); CameraError if not."""
    s = str(source).strip()
    import cv2

    if s.startswith("gst:"):
        cap = cv2.VideoCapture(s[4:], cv2.CAP_GSTREAMER)
        if not cap.isOpened():
            raise CameraError("GStreamer pipeline did not open (is OpenCV built with GStreamer? does the "
                              "pipeline end in appsink?)")
        return CaptureCamera(cap, cfg, "gstreamer", paced=False)
    if s.isdigit() or s.startswith("/dev/video"):
        dev = int(s) if s.isdigit() else s
        if isinstance(dev, str) and not os.path.exists(dev):
            raise CameraError(f"no such device {dev}")
        cap = cv2.VideoCapture(dev, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise CameraError(f"V4L2 device {dev} did not open (permissions? the user needs the video group)")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width_px)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height_px)
        cap.set(cv2.CAP_PROP_FPS, cfg.rate_hz)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a driver backlog
        return CaptureCamera(cap, cfg, f"v4l2:{dev}", paced=False)
    p = Path(os.path.expanduser(s))
    if p.is_dir():
        return ImageFolderCamera(p, cfg)
    if p.is_file():
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            raise CameraError(f"{p}: not a video OpenCV can decode")
        return CaptureCamera(cap, cfg, f"file:{p.name}", paced=True)
    raise CameraError(f"{s!r} is not a device, gst: pipeline, video file or image folder")
