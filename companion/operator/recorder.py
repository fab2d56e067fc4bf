"""Flight recorder: every message the app handles, in MCAP (companion/io/flightlog.py), for
Foxglove, PlotJuggler and `companion replay`.

:class:`Recorder` is an :class:`~companion.protocols.AppObserver`.  Its ``on_*`` methods put a
reference to the (frozen) message on a bounded queue and return; a writer thread (at nice +5, so
the control loop runs first on a busy CPU) serialises, encodes images (once: the JPEG / PNG file
is the CompressedImage's data) and writes.  Nothing on the app's loop waits for the disk.

``record.image_format``: jpg (default, ~100 kB per 960x544 frame), png (lossless, slow: low frame
rates only) or raw (foxglove.RawImage bgr8, lossless and cheap to write, ~1.5 MB a frame: what an
exact replay of a pixel-based detector needs).

Durability: messages go into an MCAP chunk in memory; every ``record.fsync_interval_s`` the
chunk is closed, written, and the file fsync'ed, so a SIGTERM / SIGKILL / crash / power cut loses
at most that long (plus what the writer had not yet taken off its queue), and the library's reader
reads a killed file up to its last complete chunk.  A new segment file starts past
``record.rotate_mb``.  A full queue drops, and counts, rather than block: images beyond
``record.max_pending_frames`` first.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.io import flightlog as fl
from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate
from companion.operator.liveview import lower_thread_priority

log = logging.getLogger(__name__)
_STOP = object()
_BOXED = ("tracking", "coasting")


class RecorderError(Exception):
    pass


def estimate_payload(e: TargetEstimate) -> dict:
    return {"t_s": e.t_s, "state": e.state.value, "box_xywh_px": fl.json_safe(e.box_xywh_px),
            "velocity_pxps": fl.json_safe(e.velocity_pxps), "score": fl.json_safe(e.score),
            "measured_box_xywh_px": fl.json_safe(e.measured_box_xywh_px), "frame_seq": int(e.frame_seq),
            "since_update_s": fl.json_safe(e.since_update_s)}


def _prompt_payload(p: dict, t_s: float) -> dict:
    box = p.get("box")
    return {"t_s": t_s, "kind": str(p.get("kind")), "x_px": fl.json_safe(p.get("x")), "y_px": fl.json_safe(p.get("y")),
            "box_xywh_px": None if box is None else fl.json_safe(np.asarray(box, float).reshape(-1))}


class Recorder:
    """``Recorder(dir, profile)``; ``start()``, then use as an observer; ``close()`` drains and fsyncs."""

    def __init__(self, directory: str | os.PathLike, profile: Any, *, argv: list[str] | None = None,
                 queue_max: int = 20000):
        self.dir = Path(directory)
        self.profile = profile
        self.cfg = profile.record
        self.argv = list(argv if argv is not None else sys.argv)
        self._q: queue.Queue = queue.Queue(maxsize=queue_max)
        self._pending_frames = 0  # images queued, not yet written (approximate across threads is fine)
        self._processed = 0
        self.counts: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        self._dropped_written: dict[str, int] = {}
        self._thread: threading.Thread | None = None
        self._seg = 0
        self._out: fl.SegmentWriter | None = None
        self._seq = 0
        self._wall0_ns = time.time_ns()
        self._t_anchor: float | None = None
        self._last_ns = self._wall0_ns
        self._target_for: tuple[int, int] | None = None  # (frame seq, log time) awaiting its target box
        self._last_state = "idle"
        self._last_flush = 0.0
        self._closed = False
        self.error: str | None = None

    @classmethod
    def for_profile(cls, profile: Any, record_dir: str | None = None, **kw) -> "Recorder":
        """``--record DIR`` records into DIR; else profile.record.dir/<UTC time>/ (relative to cwd)."""
        if record_dir:
            return cls(record_dir, profile, **kw)
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        return cls(Path(profile.record.dir) / stamp, profile, **kw)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Recorder":
        if self.dir.is_dir() and any(self.dir.glob("*.mcap")):
            raise RecorderError(f"{self.dir} already holds a recording; give a new directory")
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self.t0_s = time.monotonic()
            self._created = _dt.datetime.now(_dt.timezone.utc).isoformat()
            self._open_segment()
        except OSError as e:
            raise RecorderError(f"cannot create the recording in {self.dir}: {e}") from None
        self._last_flush = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s", self.dir)
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Drain the queue, write the closing metadata and the file's summary, fsync.  Idempotent."""
        if self._closed or self._thread is None:
            return
        self._closed = True
        try:
            self._q.put(_STOP, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout=timeout_s)

    def _meta(self) -> dict[str, str]:
        from companion.config import profile_to_toml

        # The operator token is a credential: a recording is shared, so it never carries it.
        prof = self.profile
        if prof.prompt.token:
            prof = prof.with_overrides({"prompt.token": "<redacted>"})
        return {"format": fl.FORMAT, "created_utc": self._created, "segment": str(self._seg),
                "t0_monotonic_s": repr(self.t0_s), "wall0_ns": str(self._wall0_ns), "argv": json.dumps(self.argv),
                "profile_name": str(getattr(self.profile, "name", "")),
                "profile_source": json.dumps(getattr(self.profile, "source_path", None)),
                "profile": json.dumps(prof.model_dump(mode="json")), "profile_toml": profile_to_toml(prof),
                "frame_every": str(self.cfg.frame_every), "image_format": self.cfg.image_format}

    def _close_meta(self) -> dict[str, str]:
        return {"closed": "true", "segments": str(self._seg + 1), "counts": json.dumps(self.counts),
                "dropped": json.dumps(self.dropped), "error": json.dumps(self.error),
                "t_anchor_s": json.dumps(self._t_anchor)}

    def _open_segment(self) -> None:
        # chunks well under the segment size, so that a segment ends near record.rotate_mb
        chunk = int(min(1 << 20, max(1024, self.cfg.rotate_mb * (1 << 20) / 4)))
        self._out = fl.SegmentWriter(self.dir / fl.segment_name(self._seg), self.cfg.image_format, self._meta(), chunk)

    def _rotate(self) -> None:
        self._out.finish()
        self._seg += 1
        self._open_segment()

    # ------------------------------------------------------------------ AppObserver (never blocks)
    def _put(self, kind: str, item: tuple) -> None:
        if self._closed:
            return
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped[kind] = self.dropped.get(kind, 0) + 1

    def on_frame(self, frame: Frame) -> None:
        self._put("frame", ("frame", frame))

    def on_detections(self, frame: Frame, detections: Detections) -> None:
        self._processed += 1
        keep_image = (self._processed - 1) % self.cfg.frame_every == 0
        if keep_image and self._pending_frames >= self.cfg.max_pending_frames:
            keep_image = False
            self.dropped["image"] = self.dropped.get("image", 0) + 1
        if keep_image:
            self._pending_frames += 1
        self._put("det", ("det", frame, detections, keep_image))

    def on_estimate(self, estimate: TargetEstimate) -> None:
        self._put("est", ("est", estimate))

    def on_imu(self, imu: ImuSample) -> None:
        self._put("imu", ("imu", imu))

    def on_command(self, command: AttitudeThrust, sent_t_s: float) -> None:
        self._put("cmd", ("cmd", command, sent_t_s))

    def on_state(self, old: str, new: str, reason: str, t_s: float) -> None:
        self._put("state", ("state", {"t_s": t_s, "old": str(old), "new": str(new), "reason": str(reason)}))

    def on_tracker_call(self, event: dict) -> None:
        """One tracker call (tap.py's RecordingTracker), in call order."""
        self._put("trk", ("trk", event))

    def on_prompt(self, prompt: dict, t_s: float | None = None) -> None:
        """An operator prompt ({"kind": "point", "x", "y"} | {"kind": "box", "box"} | {"kind": "release"})."""
        self._put("prompt", ("prompt", prompt, time.monotonic() if t_s is None else t_s))

    # ------------------------------------------------------------------ writer thread
    def _ns(self, t_s: float | None) -> int:
        """log_time: UTC ns at the first message + the app clock since (the clock may be simulated)."""
        if t_s is None or not np.isfinite(t_s):
            return self._last_ns  # a message without a time (release, drops): where the log is
        if self._t_anchor is None:
            self._t_anchor = float(t_s)
        return max(0, self._wall0_ns + int(round((t_s - self._t_anchor) * 1e9)))

    def _emit(self, kind: str, t_s: float | None, data: bytes, ns: int | None = None) -> None:
        ns = self._ns(t_s) if ns is None else ns
        self._out.add(kind, ns, data, self._seq)
        self._last_ns = ns
        self._seq += 1
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def _encode(self, frame: Frame) -> bytes | memoryview:
        fmt, ext = fl.IMAGE_FORMATS[self.cfg.image_format]
        img = np.ascontiguousarray(frame.image_bgr)
        if ext is None:
            return img.reshape(-1).data  # the pixels as they are, no copy
        import cv2

        params = [int(cv2.IMWRITE_JPEG_QUALITY), self.cfg.jpeg_quality] if ext == ".jpg" else [int(cv2.IMWRITE_PNG_COMPRESSION), 1]
        ok, buf = cv2.imencode(ext, img, params)
        if not ok:
            raise ValueError("image encoding failed")
        return buf.tobytes()

    def _target(self, state: str, box=None, score=None) -> None:
        seq_ns = self._target_for
        if seq_ns is not None:
            self._target_for = None
            self._emit("target_ann", None, fl.target_annotations(seq_ns[1], state, box, score), ns=seq_ns[1])

    def _det(self, f: Frame, d: Detections, keep: bool) -> None:
        ns = self._ns(f.t_s)
        image = False
        if keep:
            try:
                data = self._encode(f)
            except Exception as e:  # an odd image: the frame's record is still written, without it
                data = None
                self.dropped["image_encoding"] = self.dropped.get("image_encoding", 0) + 1
                log.warning("recorder: cannot encode frame %d: %s", f.seq, e)
            finally:
                self._pending_frames -= 1
            if data is not None:
                self._target(self._last_state)  # the previous image never got its box: none then
                self._emit("image", f.t_s, fl.image_message(ns, fl.IMAGE_FORMATS[self.cfg.image_format][0], data,
                                                           f.size_wh_px), ns=ns)
                image = True
        boxes = np.asarray(d.boxes_xywh_px).reshape(-1, 4)
        truth = fl.json_safe(f.truth_box_xywh_px)
        self._emit("det", d.t_s, fl.dumps({
            "t_s": d.t_s, "frame_seq": int(d.frame_seq), "frame_t_s": f.t_s, "size_wh_px": list(d.image_size_wh_px),
            "boxes_xywh_px": fl.rounded(boxes), "scores": fl.rounded(d.scores), "latency_s": fl.json_safe(d.latency_s),
            "mask_box_xywh_px": fl.json_safe(d.mask_box_xywh_px), "image": image, "truth_box_xywh_px": truth}))
        if image:
            self._emit("det_ann", None, fl.detections_annotations(ns, boxes, truth), ns=ns)
            self._target_for = (int(d.frame_seq), ns)

    def _write(self, item: tuple) -> None:
        kind = item[0]
        if kind == "det":
            self._det(*item[1:])
        elif kind == "frame":
            f: Frame = item[1]
            self._emit("frame", f.t_s, fl.dumps({"t_s": f.t_s, "seq": int(f.seq), "size_wh_px": list(f.size_wh_px),
                                                  "truth_box_xywh_px": fl.json_safe(f.truth_box_xywh_px)}))
        elif kind == "est":
            e: TargetEstimate = item[1]
            self._emit("est", e.t_s, fl.dumps(estimate_payload(e)))
            self._last_state = e.state.value
            if self._target_for is not None and int(e.frame_seq) == self._target_for[0]:
                boxed = e.state.value in _BOXED
                self._target(e.state.value, e.box_xywh_px if boxed else None, e.score)
        elif kind == "imu":
            i: ImuSample = item[1]
            self._emit("imu", i.t_s, fl.dumps({"t_s": i.t_s, "gyro_frd_radps": fl.json_safe(i.gyro_frd_radps),
                                                "q_frd_to_ned": fl.json_safe(i.q_frd_to_ned),
                                                "accel_frd_mps2": fl.json_safe(i.accel_frd_mps2),
                                                "z_ned_m": fl.json_safe(i.z_ned_m), "vz_ned_mps": fl.json_safe(i.vz_ned_mps),
                                                "distance_bottom_m": fl.json_safe(i.distance_bottom_m),
                                                "vx_ned_mps": fl.json_safe(i.vx_ned_mps),
                                                "vy_ned_mps": fl.json_safe(i.vy_ned_mps)}))
        elif kind == "cmd":
            _, c, sent = item
            self._emit("cmd", c.t_s, fl.dumps({"t_s": c.t_s, "sent_t_s": sent, "q_frd_to_ned": fl.json_safe(c.q_frd_to_ned),
                                                "thrust_01": fl.json_safe(c.thrust_01), "source": str(c.source),
                                                "info": fl.json_safe(c.info)}))
        elif kind == "prompt":
            p = _prompt_payload(item[1], item[2])
            self._emit("prompt", p["t_s"], fl.dumps(p))
        else:  # state / trk: plain dicts, made JSON-safe here, off the app's threads
            ev = fl.json_safe(item[1])
            self._emit(kind, ev.get("t_s"), fl.dumps(ev))

    def _run(self) -> None:
        # nice +5, not the live view's +10: the writer needs ~15 % of a core at 30 frames/s (JPEG, zstd),
        # and at +10 its CFS share beside one busy nice-0 thread is ~10 %, so on a saturated computer it
        # would fall behind for good and a kill would lose seconds; +5 gets ~25 %.
        lower_thread_priority(5)
        limit = int(self.cfg.rotate_mb * 1024 * 1024)
        interval = self.cfg.fsync_interval_s
        stop = False
        while not stop:
            try:
                item = self._q.get(timeout=max(0.0, self._last_flush + interval - time.monotonic()))
            except queue.Empty:
                item = None
            batch = [] if item is None else [item]
            while len(batch) < 500:
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            try:
                for it in batch:
                    if it is _STOP:
                        stop = True
                        continue
                    try:
                        self._write(it)
                    except (TypeError, ValueError, AttributeError) as e:  # one odd message, not the recording
                        self.dropped["unserialisable"] = self.dropped.get("unserialisable", 0) + 1
                        log.warning("recorder: cannot serialise %s: %s", it[0], e)
                    if self._out.size() >= limit:  # between items: an image and its frame's record stay together
                        self._rotate()
                if self.dropped != self._dropped_written:
                    self._dropped_written = dict(self.dropped)
                    self._emit("drop", None, fl.dumps({"counts": self._dropped_written}))
                now = time.monotonic()
                if stop or now - self._last_flush >= interval:
                    self._out.flush(fsync=True)  # closes the chunk: on disk, readable after a kill
                    self._last_flush = now
            except Exception as e:  # a full disk must not take the flight down: stop recording
                self.error = f"{type(e).__name__}: {e}"
                log.error("recorder stopped: %s", self.error)
                self._closed = True
                return
        try:
            self._target(self._last_state)
            self._out.finish(self._close_meta())
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"
            log.error("recorder: closing the recording failed: %s", self.error)
