"""The flight log format: MCAP files that Foxglove, PlotJuggler (its MCAP plugin) and ``mcap`` open.

A recording is a directory of segments ``flight-00000.mcap``, ``flight-00001.mcap`` ... (a new
one past ``record.rotate_mb``); each is a complete MCAP file (zstd chunks, lz4 with raw images;
indexed, with a summary
once closed) holding its own schemas, channels and a ``companion`` metadata record (the format,
the profile as JSON and TOML, argv, start time).  The last segment of a recording that was closed
ends with a ``companion.close`` metadata record (counts, drops, error); a killed one has none.

Channels (message encoding ``json``, one JSON Schema each, see flightlog_schemas.py)::

    /camera/image            foxglove.CompressedImage (jpeg / png) or foxglove.RawImage (bgr8):
                             every record.frame_every-th processed frame
    /camera/detections       foxglove.ImageAnnotations: the detector's boxes (white), the
                             simulator's true box (green) on that image
    /camera/target           foxglove.ImageAnnotations: the tracker's box after that frame (red) + state
    /companion/frame         every frame the app got              /companion/detections  every processed frame
    /companion/estimate      every tracker estimate               /companion/attitude    every IMU sample
    /companion/command       every setpoint sent to PX4           /companion/flight_state  transitions
    /companion/prompt        operator prompts                     /companion/tracker_call  every tracker call
    /companion/dropped       what the recorder had to drop

Messages are written in the order the app produced them (an image just before its frame's
``/companion/detections`` message); ``log_time`` is UTC ns: the wall clock at the first message
plus the app-clock time since (payloads keep the app clock as ``t_s``).  Reading goes through the
library's sequential reader, so a file cut by a kill reads up to its last complete chunk.
"""

from __future__ import annotations

import base64
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from companion.io import flightlog_schemas as S

# /3: tracker_call events carry ``call_seq`` (the order the calls took effect; replay sorts by it).
# /2 (none: written in that order already) and /3 both read and replay.
FORMAT = "companion-flightlog/3"
MAGIC = b"\x89MCAP0\r\n"
SEGMENT_GLOB = "flight-*.mcap"
META, CLOSE_META = "companion", "companion.close"
# kind -> (topic, schema); "image" takes its schema from the image format
CHANNELS: dict[str, tuple[str, S.Schema | None]] = {
    "image": ("/camera/image", None),
    "det_ann": ("/camera/detections", S.IMAGE_ANNOTATIONS),
    "target_ann": ("/camera/target", S.IMAGE_ANNOTATIONS),
    "frame": ("/companion/frame", S.FRAME),
    "det": ("/companion/detections", S.DETECTIONS),
    "est": ("/companion/estimate", S.ESTIMATE),
    "imu": ("/companion/attitude", S.ATTITUDE),
    "cmd": ("/companion/command", S.COMMAND),
    "state": ("/companion/flight_state", S.FLIGHT_STATE),
    "prompt": ("/companion/prompt", S.PROMPT),
    "trk": ("/companion/tracker_call", S.TRACKER_CALL),
    "drop": ("/companion/dropped", S.DROPPED),
}
KIND_OF_TOPIC = {topic: kind for kind, (topic, _) in CHANNELS.items()}
IMAGE_FORMATS = {"jpg": ("jpeg", ".jpg"), "png": ("png", ".png"), "raw": ("bgr8", None)}


class FlightLogError(Exception):
    pass


def segment_name(n: int) -> str:
    return f"flight-{n:05d}.mcap"


# ---------------------------------------------------------------------- payloads (pure)
def json_safe(v: Any) -> Any:
    """JSON-safe: numpy -> lists / numbers; non-finite -> None; enums -> their value."""
    if v is None or isinstance(v, (str, bool)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f" and np.isfinite(v).all():
            return v.tolist()  # the common case, in C
        return json_safe(v.tolist())
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, np.floating):
        return json_safe(float(v))
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if hasattr(v, "value"):  # enums
        return v.value
    return str(v)


def rounded(a: Any, decimals: int = 3) -> list:
    """Box / score arrays for the log: 0.001 px is far below a detector's precision, and the
    short numbers halve the JSON cost of a 300-box frame."""
    return json_safe(np.round(np.asarray(a, float), decimals))


def dumps(d: dict) -> bytes:
    return json.dumps(d, separators=(",", ":"), allow_nan=False).encode()


def stamp(ns: int) -> str:
    return '{"sec":%d,"nsec":%d}' % divmod(int(ns), 1_000_000_000)


_B64_SLICE = 3 * 65536  # a multiple of 3: the slices' base64 concatenates to the whole's


def image_message(ns: int, fmt: str, data: bytes, wh: tuple[int, int]) -> bytes:
    """foxglove.CompressedImage (jpeg / png: ``data`` is the encoded file) or foxglove.RawImage
    (bgr8: ``data`` the pixels), built as bytes: the base64 image is never re-scanned by json.
    base64 holds the GIL: slices of 192 kB (~0.3 ms each) let the control loop in between,
    where one call on a raw 960x544 frame would hold it ~3.6 ms."""
    mv = memoryview(data)
    b64 = [base64.b64encode(mv[i:i + _B64_SLICE]) for i in range(0, len(mv), _B64_SLICE)]
    if fmt == "bgr8":
        w, h = wh
        head = '{"timestamp":%s,"frame_id":"camera","width":%d,"height":%d,"encoding":"bgr8","step":%d,"data":"' % (
            stamp(ns), w, h, 3 * w)
    else:
        head = '{"timestamp":%s,"frame_id":"camera","format":"%s","data":"' % (stamp(ns), fmt)
    return b"".join([head.encode(), *b64, b'"}'])


_SEG_PX = ",".join(['{"x":%d,"y":%d}'] * 8)  # a box's 4 segments, whole pixels (the detections)
_SEG_SUBPX = ",".join(['{"x":%.1f,"y":%.1f}'] * 8)  # 0.1 px (one target / truth box)
_WHITE, _RED, _GREEN = '{"r":1,"g":1,"b":1,"a":0.8}', '{"r":1,"g":0.1,"b":0.1,"a":1}', '{"r":0.1,"g":1,"b":0.2,"a":1}'
_CLEAR = '{"r":0,"g":0,"b":0,"a":0}'


def _lines(ts: str, boxes_xywh: np.ndarray, color: str, thickness: float, subpixel: bool = True) -> str:
    """All boxes as one LINE_LIST annotation (4 segments per box), formatted in one go: a 300-box
    frame costs ~0.4 ms in whole pixels (what a drawing needs; the exact boxes are on
    /companion/detections), ~4x that as one object per box."""
    b = np.asarray(boxes_xywh, float).reshape(-1, 4)
    b = b[np.isfinite(b).all(axis=1)]
    x0, y0 = b[:, 0], b[:, 1]
    x1, y1 = x0 + b[:, 2], y0 + b[:, 3]
    segs = np.stack([x0, y0, x1, y0, x1, y0, x1, y1, x1, y1, x0, y1, x0, y1, x0, y0], axis=1)
    if not subpixel:
        segs = np.rint(segs).astype(np.int64)
    pts = ",".join([_SEG_SUBPX if subpixel else _SEG_PX] * len(segs)) % tuple(segs.ravel().tolist())
    return ('{"timestamp":%s,"type":4,"points":[%s],"outline_color":%s,"outline_colors":[],"fill_color":%s,'
            '"thickness":%.1f}' % (ts, pts, color, _CLEAR, thickness))


def _text(ts: str, x: float, y: float, text: str, color: str) -> str:
    return ('{"timestamp":%s,"position":{"x":%.1f,"y":%.1f},"text":%s,"font_size":14,"text_color":%s,'
            '"background_color":{"r":0,"g":0,"b":0,"a":0.5}}' % (ts, x, y, json.dumps(text), color))


def detections_annotations(ns: int, boxes_xywh_px: np.ndarray, truth_xywh_px=None) -> bytes:
    ts = stamp(ns)
    pts = [_lines(ts, boxes_xywh_px, _WHITE, 1.0, subpixel=False)]
    if truth_xywh_px is not None:
        pts.append(_lines(ts, np.asarray(truth_xywh_px, float), _GREEN, 1.0))
    return ('{"timestamp":%s,"circles":[],"points":[%s],"texts":[]}' % (ts, ",".join(pts))).encode()


def target_annotations(ns: int, state: str, box_xywh_px=None, score: float | None = None) -> bytes:
    """The tracker's box (red) and its state; no box when it has none (idle / lost)."""
    ts = stamp(ns)
    pts, label, x, y = "", state, 8.0, 20.0
    if box_xywh_px is not None and np.all(np.isfinite(box_xywh_px)):
        b = np.asarray(box_xywh_px, float)
        pts = _lines(ts, b, _RED, 2.0)
        x, y = float(b[0]), max(14.0, float(b[1]) - 4.0)
        if score is not None and math.isfinite(score):
            label = f"{state} {score:.2f}"
    return ('{"timestamp":%s,"circles":[],"points":[%s],"texts":[%s]}' % (ts, pts, _text(ts, x, y, label, _RED))).encode()


# ---------------------------------------------------------------------- writing one segment
class SegmentWriter:
    """One MCAP file: schemas + channels registered, the ``companion`` metadata written and on disk."""

    def __init__(self, path: Path, image_format: str, meta: dict[str, str], chunk_size: int = 1 << 20):
        from mcap.writer import CompressionType, Writer
        import mcap

        from companion import __version__

        self.path = path
        self.fh = open(path, "xb")  # never overwrite a recording
        # zstd takes back base64's third on JPEG / PNG data for ~0.3 ms a 960x544 frame; on raw
        # frames it costs ~16 ms a frame, lz4 ~1.2 ms
        compression = CompressionType.LZ4 if image_format == "raw" else CompressionType.ZSTD
        self.w = Writer(self.fh, chunk_size=chunk_size, compression=compression)
        self.w.start(profile="", library=f"companion {__version__} (mcap {getattr(mcap, '__version__', '?')})")
        self.channel: dict[str, int] = {}
        image_schema = S.RAW_IMAGE if image_format == "raw" else S.COMPRESSED_IMAGE
        schema_ids: dict[str, int] = {}
        for kind, (topic, schema) in CHANNELS.items():
            schema = schema or image_schema
            if schema["title"] not in schema_ids:
                schema_ids[schema["title"]] = self.w.register_schema(schema["title"], "jsonschema", S.encoded(schema))
            self.channel[kind] = self.w.register_channel(topic, "json", schema_ids[schema["title"]])
        self.w.add_metadata(META, meta)
        self.flush(fsync=True)

    def add(self, kind: str, log_time_ns: int, data: bytes, sequence: int) -> None:
        self.w.add_message(self.channel[kind], log_time_ns, data, log_time_ns, sequence & 0xFFFFFFFF)

    def flush(self, fsync: bool) -> None:
        """Close the chunk in progress and hand it to the OS (a killed process keeps it)."""
        self.w.flush()
        if fsync:
            os.fsync(self.fh.fileno())

    def size(self) -> int:
        return self.fh.tell()

    def finish(self, close_meta: dict[str, str] | None = None) -> None:
        if close_meta is not None:
            self.w.add_metadata(CLOSE_META, close_meta)
        self.w.finish()
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()


# ---------------------------------------------------------------------- reading
@dataclass
class FlightLog:
    path: Path
    files: list[Path]
    meta: dict[str, Any]  # the first segment's ``companion`` record, JSON fields decoded
    close: dict[str, Any] | None  # the ``companion.close`` record, None when the recording was cut
    events: list[dict] = field(default_factory=list)  # every message but the images, in file order
    torn_files: int = 0  # segments whose tail was cut (a kill mid-write) or unreadable


def _decode_meta(d: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            out[k] = v
    return out


def segment_files(path: str | os.PathLike) -> list[Path]:
    p = Path(path)
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise FlightLogError(f"{p}: no such recording (a directory of {SEGMENT_GLOB} files, or one .mcap file)")
    files = sorted(p.glob(SEGMENT_GLOB)) or sorted(p.glob("*.mcap"))
    if not files:
        raise FlightLogError(f"{p}: no {SEGMENT_GLOB} files (not a recording directory)")
    return files


def _records(path: Path, state: dict) -> Iterator[tuple[str, Any]]:
    """("meta", Metadata) / (kind, Message) in file order; stops quietly at a cut tail
    (state["torn"] = True)."""
    from mcap.exceptions import InvalidMagic
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC))
        if head != MAGIC[: len(head)]:
            raise FlightLogError(f"{path}: not an MCAP file")
        fh.seek(0)
        try:
            it = StreamReader(fh, validate_crcs=True).records
            topics: dict[int, str] = {}
            for r in it:
                if isinstance(r, Message):
                    kind = KIND_OF_TOPIC.get(topics.get(r.channel_id, ""))
                    if kind is not None:
                        yield kind, r
                elif isinstance(r, Channel):
                    topics[r.id] = r.topic
                elif isinstance(r, Metadata):
                    yield "meta", r
        except InvalidMagic:
            raise FlightLogError(f"{path}: not an MCAP file") from None
        except Exception:  # EndOfFile / a torn chunk / a CRC mismatch: what a kill mid-write leaves
            state["torn"] = True


def iter_events(files: list[Path], images: bool = False, torn: list | None = None,
                meta: list | None = None) -> Iterator[dict]:
    """Every message as a dict (payload + ``k`` = kind), in the order written.  With ``images`` a
    /companion/detections event whose frame image was recorded carries ``image_msg`` (the decoded
    camera message: ``format`` / ``encoding``, ``data`` base64, ...).  Cut files are appended to
    ``torn``, metadata records to ``meta``."""
    for path in files:
        state: dict = {}
        last_image: bytes | None = None
        for kind, r in _records(path, state):
            if kind == "meta":
                if meta is not None:
                    meta.append(r)
                continue
            if kind == "image":
                last_image = r.data
                continue
            ev = json.loads(r.data)
            ev["k"] = kind
            if kind == "det" and ev.get("image"):
                if last_image is None:
                    ev["image"] = False  # its image was lost with a torn chunk
                elif images:
                    ev["image_msg"] = json.loads(last_image)
                last_image = None
            yield ev
        if torn is not None and state.get("torn"):
            torn.append(path)


def read_flightlog(path: str | os.PathLike) -> FlightLog:
    """Metadata and every non-image event of a recording (a directory or one .mcap file), in one pass."""
    files = segment_files(path)
    torn: list = []
    records: list = []
    events = list(iter_events(files, images=False, torn=torn, meta=records))
    meta = next((_decode_meta(r.metadata) for r in records if r.name == META), None)
    close = next((_decode_meta(r.metadata) for r in reversed(records) if r.name == CLOSE_META), None)
    if meta is None or not str(meta.get("format", "")).startswith("companion-flightlog/"):
        raise FlightLogError(f"{files[0]}: unknown format {None if meta is None else meta.get('format')!r} "
                             f"(no {META!r} metadata of a companion recording)")
    return FlightLog(Path(path), files, meta, close, events, len(torn))


def decode_image(msg: dict) -> np.ndarray | None:
    """A /camera/image message (as iter_events gives it) -> BGR uint8 image, or None."""
    import cv2

    data = base64.b64decode(msg.get("data", ""))
    if msg.get("encoding") == "bgr8":
        w, h = int(msg["width"]), int(msg["height"])
        if len(data) != w * h * 3:
            return None
        return np.frombuffer(data, np.uint8).reshape(h, w, 3)
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def image_bytes(msg: dict) -> tuple[bytes, str]:
    """The image as a file's bytes and extension (jpeg / png as recorded; raw -> png)."""
    if msg.get("encoding") == "bgr8":
        import cv2

        ok, buf = cv2.imencode(".png", decode_image(msg))
        return buf.tobytes(), ".png"
    return base64.b64decode(msg["data"]), ".png" if msg.get("format") == "png" else ".jpg"
