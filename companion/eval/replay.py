"""Replay a flight recording (MCAP, companion/io/flightlog.py): re-run perception and tracking, score it like `companion eval`.

A fresh perception + tracker is built from a profile (the recording's own by default, or another
one: another detector, other tracker weights), and every recorded frame's detections re-computed.

When the app's tracker was wrapped in tap.py's RecordingTracker, the recording holds every tracker
call on /companion/tracker_call ("calls" mode): the replay re-issues each (predict with the same
time and gyro, update / start on the re-computed detections of the same frame -- a recorded
``select_point`` / ``select_box`` is a ``start`` with a PointPrompt / BoxPrompt --, release) in the
order the calls took effect (their ``call_seq``: :func:`companion.operator.tap.call_schedule`; the
written order in recordings without it), and compares each result with the live one.  Otherwise
("events" mode) it rebuilds the calls from the observer events:

* an attitude sample -> ``tracker.predict(t, gyro)``;
* a processed frame with an image -> ``perception.process(frame, mask)`` then ``tracker.update`` (or, on the
  frame where the live tracker started on a target, ``tracker.start`` with a PointPrompt at the operator's
  prompt point, or at the centre of the live tracker's first box when no prompt was recorded);
* a release (recorded prompt, or the live tracker going back to idle) -> ``tracker.release()``.

With the recording's own profile the mask box of the masked re-feed is the one the live run used
(recorded), so a lossless (png) recording of a deterministic perception reproduces the live boxes.

Per replayed frame the box compared is the result of that frame's update / select ("calls"), or
the estimate just before the next frame's detections arrive, live (its last ``est`` event) and
replayed alike ("events").  Metrics are
``companion.eval``'s own (sequence_metrics, summarise, write_summary, the plots, render_sequence):
OUT/vs_live/ takes the live tracker's boxes as the annotation, OUT/vs_truth/ (when the recording has
the simulator's truth boxes) scores replay and live against the truth.  A recording cut by
SIGTERM / a crash (a torn last chunk, no closing metadata) replays up to its last complete chunk.
Images are decoded while replaying, one at a time (a flight's images do not fit in memory).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from companion.eval.replay_report import score, write_eval_outputs  # noqa: F401 (score: this module's API too)
from companion.messages import BoxPrompt, Frame, PointPrompt, TrackState

NAN4 = [math.nan] * 4


class ReplayError(Exception):
    pass


@dataclass
class Recording:
    dir: Path
    manifest: dict  # the recording's metadata (format, profile, argv ...) + closed / counts / dropped / segments
    events: list[dict]  # every message but the images, in the order written (``k`` = kind)
    torn_lines: int = 0  # segments whose tail was cut by a kill
    segments: list[Path] = field(default_factory=list)

    def profile(self):
        from companion.config import Profile

        return Profile.model_validate(self.manifest["profile"])

    def stream(self):
        """The events again, in the same order, the processed frames' images attached (``image_msg``)."""
        from companion.io.flightlog import iter_events

        for i, ev in enumerate(iter_events(self.segments, images=True)):
            if i >= len(self.events):
                return  # a recording still being written: only what was loaded
            yield ev


def load_recording(path: str | Path) -> Recording:
    """A recording directory (flight-*.mcap segments) or one .mcap file."""
    from companion.io.flightlog import FlightLogError, read_flightlog

    try:
        log = read_flightlog(path)
    except FlightLogError as e:
        raise ReplayError(str(e)) from None
    manifest = dict(log.meta)
    close = log.close or {}
    manifest.update(closed=log.close is not None, counts=close.get("counts", {}), dropped=close.get("dropped", {}),
                    error=close.get("error"), segments=len(log.files))
    d = Path(path)
    return Recording(d if d.is_dir() else d.parent, manifest, log.events, log.torn_files, log.files)


def _box(b) -> list[float]:
    if b is None:
        return NAN4
    a = [math.nan if v is None else float(v) for v in b]
    return a if len(a) == 4 else NAN4


def _est_box(state: str, box) -> list[float]:
    return _box(box) if state in ("tracking", "coasting") else NAN4


def _selections(events: list[dict]) -> tuple[dict[int, tuple[float, float]], set[int]]:
    """Where the live tracker started on a target: {event index of the det to select on: point},
    and the event indices where it was released (an est back to idle, or a release prompt)."""
    select_at: dict[int, tuple[float, float]] = {}
    release_at: set[int] = set()
    det_index_of_seq: dict[int, int] = {}
    live = "idle"
    pending: tuple[float, float] | None = None
    for i, ev in enumerate(events):
        k = ev.get("k")
        if k == "det":
            det_index_of_seq.setdefault(int(ev["frame_seq"]), i)
        elif k == "prompt":
            if ev.get("kind") == "point":
                pending = (float(ev["x_px"]), float(ev["y_px"]))
            elif ev.get("kind") == "box":
                b = ev["box_xywh_px"]
                pending = (b[0] + b[2] / 2, b[1] + b[3] / 2)
            elif ev.get("kind") == "release":
                release_at.add(i)
        elif k == "est":
            st = ev.get("state", "idle")
            if live == "idle" and st != "idle":
                j = det_index_of_seq.get(int(ev.get("frame_seq", -1)))
                if j is not None:
                    b = _box(ev.get("box_xywh_px"))
                    select_at[j] = pending if pending is not None else (b[0] + b[2] / 2, b[1] + b[3] / 2)
                pending = None
            elif live != "idle" and st == "idle":
                release_at.add(i)
            live = st
    return select_at, release_at


def _setup(rec: Recording, profile, perception, tracker):
    from companion.frames import PinholeCamera
    from companion.perception import build_perception
    from companion.tracking import Tracker

    profile = profile or rec.profile()
    perception = perception or build_perception(profile)
    tracker = tracker or Tracker(profile.tracker, PinholeCamera.from_config(profile.camera))
    return profile, perception, tracker


class _Frames:
    """Recorded images -> Frames -> (re-computed) detections, cached by frame seq.  With
    ``frames_dir`` each replayed image is also written there as a file (for --render)."""

    def __init__(self, perception, use_recorded_masks: bool, frames_dir: Path | None = None):
        self.perception, self.use_masks, self.frames_dir = perception, use_recorded_masks, frames_dir
        self.dets: dict[int, Any] = {}
        self.images: dict[int, np.ndarray] = {}
        self.truth: dict[int, list[float]] = {}
        self.files: dict[int, str | None] = {}
        self.missing = 0
        self.perception_s = 0.0

    def _save(self, seq: int, msg: dict) -> str | None:
        from companion.io.flightlog import image_bytes

        if self.frames_dir is None:
            return None
        data, ext = image_bytes(msg)
        path = self.frames_dir / f"{seq:08d}{ext}"
        path.write_bytes(data)
        return str(path)

    def process(self, ev: dict, tracker) -> bool:
        from companion.io.flightlog import decode_image

        msg = ev.get("image_msg")
        if msg is None:
            return False  # subsampled or dropped image: nothing to re-run
        img = decode_image(msg)
        if img is None:
            self.missing += 1
            return False
        seq, truth = int(ev["frame_seq"]), ev.get("truth_box_xywh_px")
        frame = Frame(t_s=float(ev.get("frame_t_s", ev["t_s"])), seq=seq, image_bgr=img,
                      truth_box_xywh_px=None if truth is None else tuple(_box(truth)))
        if self.use_masks:
            m = ev.get("mask_box_xywh_px")
            mask = None if m is None else np.asarray(_box(m), float)
        else:
            mask = tracker.mask_box()
        t0 = time.perf_counter()
        self.dets[seq] = self.perception.process(frame, mask)
        self.perception_s += time.perf_counter() - t0
        for old in [k for k in self.dets if k < seq - 30]:  # keep memory bounded
            self.dets.pop(old, None)
            self.images.pop(old, None)
        self.images[seq], self.truth[seq], self.files[seq] = img, _box(truth), self._save(seq, msg)
        return True


def _summary(rec: Recording, events: list[dict], rows: list[dict], frames: _Frames, profile, perception, **extra) -> dict:
    return {"rows": rows, "replayed": len(rows), "missing_images": frames.missing, "perception_s": frames.perception_s,
            "det_events": sum(1 for e in events if e.get("k") == "det"),
            "image_events": sum(1 for e in events if e.get("k") == "det" and e.get("image")),
            "last_event_t": max((float(e["t_s"]) for e in events if isinstance(e.get("t_s"), (int, float))), default=None),
            "torn_lines": rec.torn_lines, "closed": bool(rec.manifest.get("closed")), "profile": profile.name,
            "perception": getattr(perception, "name", type(perception).__name__), **extra}


def replay_recording(rec: Recording, profile=None, *, perception=None, tracker=None,
                     use_recorded_masks: bool | None = None, frames_dir: Path | None = None) -> dict[str, Any]:
    """Re-run perception + tracking; returns {"rows": [...], "replayed": n, "mode": ...} (no metrics).

    "calls" mode (the recording has tap.py's ``trk`` events): the live tracker's calls are re-issued
    one for one.  "events" mode (observer events only): predict at every IMU sample, update at every
    frame, select / release where the live estimates changed (see the module docstring)."""
    if use_recorded_masks is None:
        use_recorded_masks = profile is None
    profile, perception, tracker = _setup(rec, profile, perception, tracker)
    if frames_dir is not None:
        Path(frames_dir).mkdir(parents=True, exist_ok=True)
    frames = _Frames(perception, use_recorded_masks, None if frames_dir is None else Path(frames_dir))
    if any(e.get("k") == "trk" for e in rec.events):
        return _replay_calls(rec, profile, perception, tracker, frames)
    return _replay_events(rec, profile, perception, tracker, frames)


def _replay_calls(rec, profile, perception, tracker, frames: _Frames) -> dict[str, Any]:
    from companion.operator.tap import call_schedule

    rows: list[dict] = []
    stats = {"pred_err": 0.0, "preds": 0, "skipped": 0}
    schedule = call_schedule(rec.events)  # the calls in the order they took effect (call_seq)
    for i, ev in enumerate(rec.stream()):
        if ev.get("k") == "det":
            frames.process(ev, tracker)
        for call in schedule.get(i, ()):
            _reissue(call, tracker, frames, rows, stats)
    return _summary(rec, rec.events, rows, frames, profile, perception, mode="calls", predicts=stats["preds"],
                    predict_max_abs_px=stats["pred_err"], skipped_calls=stats["skipped"],
                    selections=sum(1 for r in rows if r["op"] != "update"),
                    releases=sum(1 for e in rec.events if e.get("k") == "trk" and e.get("op") == "release"),
                    prepared_not_updated=_prepared_not_updated(rec.events))


def _prepared_not_updated(events: list[dict]) -> int:
    """Frames the live tracker prepared, never updated (or started on: their detection failed), and
    updated after: its template layer had moved on them where the replay cannot follow
    (tap.RecordingTracker._prepare).  Not the last frames, whose update the recording's end cut."""
    trk = [e for e in events if e.get("k") == "trk"]
    frame_calls = [i for i, e in enumerate(trk) if e.get("op") in ("update", "select_point", "select_box")]
    done = {trk[i].get("t_s") for i in frame_calls}
    last = frame_calls[-1] if frame_calls else -1
    return sum(1 for i, e in enumerate(trk[:last]) if e.get("op") == "prepare" and e.get("t_s") not in done)


def _reissue(ev: dict, tracker, frames: _Frames, rows: list[dict], stats: dict) -> None:
    """One recorded tracker call on the replay's tracker; an update / start adds its row."""
    op = ev.get("op")
    out = ev.get("result") or {}
    live_state = out.get("state", "idle")
    if op == "predict":
        g = ev.get("gyro_frd_radps")
        gyro = None if g is None else np.asarray([math.nan if v is None else v for v in g], float)
        est = tracker.predict(float(ev["t_s"]), gyro)
        lb, rb = _est_box(live_state, out.get("box_xywh_px")), _est_box(est.state.value, est.box_xywh_px.tolist())
        if all(math.isfinite(v) for v in lb + rb):
            stats["pred_err"] = max(stats["pred_err"], max(abs(a - b) for a, b in zip(lb, rb)))
        stats["preds"] += 1
    elif op == "release":
        tracker.release()
    elif op in ("update", "select_point", "select_box"):
        seq = ev.get("frame_seq")
        dets = frames.dets.get(seq) if seq is not None else None
        if dets is None and op != "select_box":
            stats["skipped"] += 1  # its frame's image was not recorded
            return
        img = frames.images.get(seq) if ev.get("image") else None
        if op == "update":
            est = tracker.update(img, dets)
        elif op == "select_point":
            est = tracker.start(img, dets, PointPrompt(float(ev["x_px"]), float(ev["y_px"])))
        else:
            est = tracker.start(img, dets, BoxPrompt(np.asarray(_box(ev["box_xywh_px"]), float)))
        if seq is None or seq not in frames.truth:
            return
        st = est.state.value
        rows.append({"seq": int(seq), "t": float(ev.get("t_s") or dets.t_s), "op": op, "truth": frames.truth[seq],
                     "image": frames.files.get(seq), "live_state": live_state,
                     "live_box": _est_box(live_state, out.get("box_xywh_px")),
                     "replay_state": st, "replay_box": _est_box(st, est.box_xywh_px.tolist())})


def _replay_events(rec, profile, perception, tracker, frames: _Frames) -> dict[str, Any]:
    events = rec.events
    select_at, release_at = _selections(events)
    rows: list[dict] = []
    live_last: dict | None = None
    open_row: dict | None = None
    replay_est = None

    def close_row() -> None:
        if open_row is None:
            return
        le = live_last or {"state": "idle", "box_xywh_px": None}
        open_row["live_state"] = le["state"]
        open_row["live_box"] = _est_box(le["state"], le.get("box_xywh_px"))
        st = replay_est.state.value if replay_est is not None else "idle"
        open_row["replay_state"] = st
        open_row["replay_box"] = _est_box(st, None if replay_est is None else replay_est.box_xywh_px.tolist())
        rows.append(open_row)

    for i, ev in enumerate(rec.stream()):
        k = ev.get("k")
        if i in release_at:
            tracker.release()
            replay_est = None
        if k == "imu":
            g = ev.get("gyro_frd_radps")
            gyro = None if g is None or any(v is None for v in g) else np.asarray(g, float)
            replay_est = tracker.predict(float(ev["t_s"]), gyro)
        elif k == "est":
            live_last = ev
        elif k == "det":
            if not frames.process(ev, tracker):
                continue
            close_row()
            seq = int(ev["frame_seq"])
            dets, img = frames.dets[seq], frames.images[seq]
            if i in select_at:
                x, y = select_at[i]
                replay_est = tracker.start(img, dets, PointPrompt(x, y))
            else:
                replay_est = tracker.update(img, dets)
            open_row = {"seq": seq, "t": dets.t_s, "op": "update", "truth": frames.truth[seq], "image": frames.files[seq]}
    close_row()
    return _summary(rec, events, rows, frames, profile, perception, mode="events",
                    selections=len(select_at), releases=len(release_at))


def run_replay(directory: str | Path, profile=None, out: str | Path | None = None, render: bool = False) -> dict[str, Any]:
    """Load, replay, score; write OUT/replay.json + OUT/boxes.csv, and `companion eval`'s files in
    OUT/vs_live/ (the live tracker's boxes as the annotation) and, when the recording has the
    simulator's truth, OUT/vs_truth/ (replay and live against the truth); with ``render`` the
    replayed frames in OUT/frames/ (as recorded; raw frames as PNG) and the videos."""
    rec = load_recording(directory)
    out_dir = Path(out) if out else rec.dir / "replay"
    out_dir.mkdir(parents=True, exist_ok=True)
    result = replay_recording(rec, profile, frames_dir=out_dir / "frames" if render else None)
    metrics = score(result)
    rows = result["rows"]
    with open(out_dir / "boxes.csv", "w", encoding="utf-8") as fh:
        fh.write("seq,t_s,live_state,live_x,live_y,live_w,live_h,replay_state,replay_x,replay_y,replay_w,replay_h,"
                 "truth_x,truth_y,truth_w,truth_h\n")
        for r in rows:
            vals = [r["seq"], f"{r['t']:.6f}", r["live_state"], *r["live_box"], r["replay_state"], *r["replay_box"], *r["truth"]]
            fh.write(",".join(str(v) for v in vals) + "\n")
    if rows:
        name = rec.dir.name or "recording"
        rp = np.array([r["replay_box"] for r in rows], float)
        lv = np.array([r["live_box"] for r in rows], float)
        tr = np.array([r["truth"] for r in rows], float)
        notes = [f"recording {rec.dir} ({len(rows)} frames replayed, mode {result['mode']})",
                 f"replay profile {result['profile']} (perception {result['perception']})"]
        write_eval_outputs(out_dir / "vs_live", name, rows, lv, {"replay": rp},
                           notes + ["annotation = the live tracker's boxes (frames where it had none are left out)"], render)
        metrics["outputs"] = [str(out_dir / "vs_live")]
        if np.any(np.all(np.isfinite(tr), axis=1)):
            write_eval_outputs(out_dir / "vs_truth", name, rows, tr, {"replay": rp, "live": lv},
                               notes + ["annotation = the simulator's true box"], render)
            metrics["outputs"].append(str(out_dir / "vs_truth"))
    (out_dir / "replay.json").write_text(json.dumps(metrics, indent=1, allow_nan=False, default=str), encoding="utf-8")
    metrics["out_dir"] = str(out_dir)
    return metrics
