"""Flight recorder: every message the app handles, on disk, for `companion replay`.

:class:`Recorder` is an :class:`~companion.protocols.AppObserver`.  Its ``on_*`` methods put a
reference to the (frozen) message on a bounded queue and return; a writer thread (at nice +10, so
the control loop runs first on a busy CPU) serialises, encodes images and writes.  Nothing on the app's loop waits for the disk.

Layout of a recording directory::

    manifest.json          format, start times, the profile used (JSON + TOML, prompt.token redacted),
                           argv; rewritten at close
    events-00000.jsonl     one JSON object per line, in the order the app produced them;
    events-00001.jsonl     a new segment past record.rotate_mb
    frames/00000042.jpg    the image of processed frame 42 (every record.frame_every-th); record.image_format:
                           jpg (default, ~7 ms and ~100 kB per 960x544 frame here), bmp (lossless, raw:
                           ~1.5 ms, 1.5 MB: what an exact replay of a pixel-based detector needs), png
                           (lossless, compressed, ~90 ms: only for low frame rates)

Event lines (``k`` = kind; times ``t`` are the app's ``time.monotonic()`` seconds, boxes xywh px)::

    {"k":"frame","t","seq","wh":[w,h],"truth":[x,y,w,h]|null}          every frame the app got
    {"k":"det","t","seq","wh","boxes":[[x,y,w,h]..],"scores":[..],"lat","mask":[..]|null,
     "file":"frames/..."|null,"truth"}                                   every processed frame
    {"k":"est","t","state","box","vel","score","mbox","seq","since"}    every tracker estimate
    {"k":"imu","t","gyro":[p,q,r],"q":[w,x,y,z],"acc":[..]|null}        every IMU / attitude sample
    {"k":"cmd","t","sent","q":[w,x,y,z],"thrust","src","info"}          every command sent to PX4
    {"k":"state","t","old","new","reason"}                               flight state transitions
    {"k":"prompt","t","kind":"point"|"box"|"release","x","y"|"box"}     operator prompts
    {"k":"trk","op",...}                    every tracker call with inputs and result (tap.py), if wrapped
    {"k":"drop","what","n"}                                              what the recorder had to drop

Durability: each batch is written and flushed to the OS at once (a SIGTERM / SIGKILL / crash of the
process keeps everything the writer thread has taken, i.e. all but the last few milliseconds);
the segment is fsync'ed every ``record.fsync_interval_s`` (a power cut loses at most that).  An
image file is complete (written, then renamed) before the line that names it is written.  A
reader must accept a torn last line (see replay.py).  A full queue drops, and counts, rather
than block: images beyond ``record.max_pending_frames`` first.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate
from companion.operator.liveview import lower_thread_priority

log = logging.getLogger(__name__)
FORMAT = "companion-recording/1"
_STOP = object()


class RecorderError(Exception):
    pass


def _f(v: Any) -> Any:
    """JSON-safe: numpy -> lists / floats; non-finite -> None."""
    if v is None:
        return None
    if isinstance(v, np.ndarray):
        return [_f(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_f(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, dict):
        return {str(k): _f(x) for k, x in v.items()}
    if hasattr(v, "value"):  # enums
        return v.value
    return str(v)


def estimate_event(e: TargetEstimate) -> dict:
    return {"k": "est", "t": e.t_s, "state": e.state.value, "box": _f(e.box_xywh_px), "vel": _f(e.velocity_pxps),
            "score": _f(e.score), "mbox": _f(e.measured_box_xywh_px), "seq": int(e.frame_seq),
            "since": _f(e.since_update_s)}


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
        self._fh = None
        self._last_fsync = 0.0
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
        if (self.dir / "manifest.json").exists():
            raise RecorderError(f"{self.dir} already holds a recording; give a new directory")
        try:
            (self.dir / "frames").mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise RecorderError(f"cannot create recording directory {self.dir}: {e}") from None
        self.t0_s = time.monotonic()
        self._write_manifest(closed=False)
        self._open_segment()
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        log.info("recording to %s", self.dir)
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Drain the queue, fsync, and mark the manifest closed.  Idempotent."""
        if self._closed or self._thread is None:
            return
        self._closed = True
        try:
            self._q.put(_STOP, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout=timeout_s)
        self._write_manifest(closed=True)

    def _write_manifest(self, closed: bool) -> None:
        from companion.config import profile_to_toml

        # The operator token is a credential: a recording is shared, so it never carries it.
        prof = self.profile
        if prof.prompt.token:
            prof = prof.with_overrides({"prompt.token": "<redacted>"})
        m = {
            "format": FORMAT,
            "created_utc": getattr(self, "_created", None) or _dt.datetime.now(_dt.timezone.utc).isoformat(),
            "t0_monotonic_s": self.t0_s,
            "argv": self.argv,
            "profile_name": getattr(self.profile, "name", ""),
            "profile_source": getattr(self.profile, "source_path", None),
            "profile": prof.model_dump(mode="json"),
            "profile_toml": profile_to_toml(prof),
            "frame_every": self.cfg.frame_every,
            "image_format": self.cfg.image_format,
            "segments": self._seg + 1,
            "closed": closed,
            "counts": dict(self.counts),
            "dropped": dict(self.dropped),
            "error": self.error,
        }
        self._created = m["created_utc"]
        tmp = self.dir / "manifest.json.tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(m, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.dir / "manifest.json")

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
        self._put("state", ("raw", {"k": "state", "t": t_s, "old": str(old), "new": str(new), "reason": str(reason)}))

    def on_tracker_call(self, event: dict) -> None:
        """One tracker call (tap.py's RecordingTracker), in call order."""
        self._put("trk", ("raw", event))

    def on_prompt(self, prompt: dict, t_s: float | None = None) -> None:
        """An operator prompt ({"kind": "point", "x", "y"} | {"kind": "box", "box"} | {"kind": "release"})."""
        ev = {"k": "prompt", "t": time.monotonic() if t_s is None else t_s}
        ev.update(prompt)
        self._put("prompt", ("raw", ev))

    # ------------------------------------------------------------------ writer thread
    def _open_segment(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._seg += 1
        self._fh = open(self.dir / f"events-{self._seg:05d}.jsonl", "a", encoding="utf-8")

    def _image_file(self, frame: Frame) -> str | None:
        import cv2

        ext = self.cfg.image_format
        rel = f"frames/{int(frame.seq):08d}.{ext}"
        params = {"jpg": [int(cv2.IMWRITE_JPEG_QUALITY), self.cfg.jpeg_quality],
                  "png": [int(cv2.IMWRITE_PNG_COMPRESSION), 1]}.get(ext, [])
        ok, buf = cv2.imencode("." + ext, np.ascontiguousarray(frame.image_bgr), params)
        if not ok:
            return None
        tmp = self.dir / (rel + ".tmp")
        with open(tmp, "wb") as fh:
            fh.write(buf.tobytes())
        os.replace(tmp, self.dir / rel)
        return rel

    def _event(self, item: tuple) -> dict:
        kind = item[0]
        if kind == "frame":
            f: Frame = item[1]
            return {"k": "frame", "t": f.t_s, "seq": int(f.seq), "wh": list(f.size_wh_px), "truth": _f(f.truth_box_xywh_px)}
        if kind == "det":
            _, f, d, keep = item
            rel = None
            if keep:
                try:
                    rel = self._image_file(f)
                finally:
                    self._pending_frames -= 1
            return {"k": "det", "t": d.t_s, "seq": int(d.frame_seq), "ft": f.t_s, "wh": list(d.image_size_wh_px),
                    "boxes": _f(np.asarray(d.boxes_xywh_px).reshape(-1, 4)), "scores": _f(d.scores),
                    "lat": _f(d.latency_s), "mask": _f(d.mask_box_xywh_px), "file": rel,
                    "truth": _f(f.truth_box_xywh_px)}
        if kind == "est":
            return estimate_event(item[1])
        if kind == "imu":
            i: ImuSample = item[1]
            return {"k": "imu", "t": i.t_s, "gyro": _f(i.gyro_frd_radps), "q": _f(i.q_frd_to_ned), "acc": _f(i.accel_frd_mps2)}
        if kind == "cmd":
            _, c, sent = item
            return {"k": "cmd", "t": c.t_s, "sent": sent, "q": _f(c.q_frd_to_ned), "thrust": _f(c.thrust_01),
                    "src": c.source, "info": _f(c.info)}
        return _f(item[1])  # a plain dict event: made JSON-safe here, off the app's threads

    def _run(self) -> None:
        lower_thread_priority()
        limit = int(self.cfg.rotate_mb * 1024 * 1024)
        stop = False
        while not stop:
            try:
                item = self._q.get(timeout=self.cfg.fsync_interval_s)
            except queue.Empty:
                item = None
            batch = [] if item is None else [item]
            while len(batch) < 500:
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            try:
                lines = []
                for it in batch:
                    if it is _STOP:
                        stop = True
                        continue
                    try:
                        ev = self._event(it)
                        line = json.dumps(ev, separators=(",", ":"), allow_nan=False)
                    except (TypeError, ValueError, AttributeError) as e:  # one odd message, not the recording
                        self.dropped["unserialisable"] = self.dropped.get("unserialisable", 0) + 1
                        log.warning("recorder: cannot serialise %s: %s", it[0], e)
                        continue
                    self.counts[ev["k"]] = self.counts.get(ev["k"], 0) + 1
                    lines.append(line)
                if self.dropped != self._dropped_written:
                    self._dropped_written = dict(self.dropped)
                    lines.append(json.dumps({"k": "drop", **self._dropped_written}))
                if lines:
                    self._fh.write("\n".join(lines) + "\n")
                    self._fh.flush()  # in the OS now: survives the process being killed
                now = time.monotonic()
                if stop or now - self._last_fsync >= self.cfg.fsync_interval_s:
                    os.fsync(self._fh.fileno())
                    self._last_fsync = now
                if self._fh.tell() >= limit:
                    self._open_segment()
            except Exception as e:  # a full disk must not take the flight down: stop recording
                self.error = f"{type(e).__name__}: {e}"
                log.error("recorder stopped: %s", self.error)
                self._closed = True
                return
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
