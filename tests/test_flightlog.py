"""The flight log is MCAP that other tools read: a recording read back with the mcap library's own
readers (not ours): schemas and channels as Foxglove expects them, every message valid against its
channel's JSON Schema, the images decodable, the boxes on the video where the app had them, and a
file cut by a kill readable up to its last complete chunk."""

from __future__ import annotations

import base64
import json
import time

import cv2
import jsonschema
import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk

from companion.config import load_profile
from companion.eval.replay import load_recording
from companion.io.flightlog import KIND_OF_TOPIC
from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate, TrackState
from companion.operator.recorder import Recorder
from companion.operator.tap import call_event

W, H = 96, 64


def _flight(rec: Recorder, frames: int, pause_s: float = 0.0) -> dict[int, dict]:
    """Frames with two detections each, the tracker on the first one from frame 3; -> what was fed, by seq."""
    rng = np.random.default_rng(1)
    fed = {}
    rec.on_state("CONNECTING", "WAITING_FOR_TARGET", "link up", 100.0)
    for s in range(1, frames + 1):
        t = 100.0 + s / 30
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        truth = (10.0 + s, 12.0, 20.0, 18.0)
        f = Frame(t_s=t, seq=s, image_bgr=img, truth_box_xywh_px=truth)
        boxes = np.array([[10.0 + s, 12.0, 20.0, 18.0], [60.0, 30.0, 12.5, 9.25]], np.float32)
        d = Detections(t_s=t, frame_seq=s, image_size_wh_px=(W, H), boxes_xywh_px=boxes,
                       scores=np.array([0.9, 0.4], np.float32), latency_s=0.01)
        rec.on_frame(f)
        rec.on_detections(f, d)
        state = TrackState.TRACKING if s >= 3 else TrackState.IDLE
        box = boxes[0].astype(float) + 0.5 if s >= 3 else np.full(4, np.nan)
        est = TargetEstimate(t_s=t, state=state, box_xywh_px=box, velocity_pxps=np.zeros(2), score=0.8,
                             frame_seq=s if s >= 3 else -1)
        rec.on_tracker_call(call_event("update", est, detections=d, img=True))
        rec.on_estimate(est)
        for k in range(3):
            ti = t + k / 100
            rec.on_imu(ImuSample(t_s=ti, gyro_frd_radps=[0.01, -0.02, 0.03 * k], q_frd_to_ned=[1.0, 0, 0, 0],
                                 z_ned_m=-1.5, vz_ned_mps=0.1))
            rec.on_command(AttitudeThrust(t_s=ti, q_frd_to_ned=np.array([1.0, 0, 0, 0]), thrust_01=0.55, source="visual"), ti)
        fed[s] = {"img": img, "boxes": boxes, "truth": truth, "target": box if s >= 3 else None}
        if pause_s:
            time.sleep(pause_s)
    return fed


def _prof(**rec):
    return load_profile("indoor").with_overrides({f"record.{k}": v for k, v in rec.items()})


def _box_of_segments(points: list[dict]) -> list[list[float]]:
    """LINE_LIST points (8 per box: 4 segments) -> [x, y, w, h] per box."""
    out = []
    for i in range(0, len(points), 8):
        xs = [p["x"] for p in points[i:i + 8]]
        ys = [p["y"] for p in points[i:i + 8]]
        out.append([min(xs), min(ys), max(xs) - min(xs), max(ys) - min(ys)])
    return out


@pytest.mark.parametrize("fmt", ["jpg", "png", "raw"])
def test_a_recording_read_back_with_the_mcap_library(tmp_path, fmt):
    rec = Recorder(tmp_path / "r", _prof(image_format=fmt)).start()
    fed = _flight(rec, 12)
    rec.close()
    (path,) = sorted((tmp_path / "r").glob("*.mcap"))
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert reader.get_header().library.startswith("companion ")
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes  # indexed and closed: Foxglove seeks in it
        topics = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()}
        assert topics["/camera/image"] == ("foxglove.RawImage" if fmt == "raw" else "foxglove.CompressedImage", "json")
        assert topics["/camera/detections"] == ("foxglove.ImageAnnotations", "json")
        assert topics["/camera/target"] == ("foxglove.ImageAnnotations", "json")
        for topic, name in (("/companion/attitude", "companion.Attitude"), ("/companion/command", "companion.AttitudeCommand"),
                            ("/companion/flight_state", "companion.FlightState"),
                            ("/companion/tracker_call", "companion.TrackerCall"), ("/companion/detections", "companion.Detections")):
            assert topics[topic] == (name, "json")
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        schemas = {s.id: json.loads(s.data) for s in summary.schemas.values()}
        for s in schemas.values():
            jsonschema.Draft202012Validator.check_schema(s)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert json.loads(meta["companion"]["profile"])["record"]["image_format"] == fmt
        assert meta["companion.close"]["closed"] == "true"
        by_topic: dict[str, list] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            body = json.loads(msg.data)
            jsonschema.validate(body, schemas[schema.id])  # every message valid against its channel's schema
            by_topic.setdefault(channel.topic, []).append((msg, body))
    assert len(by_topic["/companion/attitude"]) == 36 and len(by_topic["/companion/tracker_call"]) == 12
    images, dets = by_topic["/camera/image"], by_topic["/camera/detections"]
    targets = by_topic["/camera/target"]
    assert len(images) == len(dets) == len(targets) == 12
    for s, ((imsg, im), (dmsg, da), (tmsg, ta)) in enumerate(zip(images, dets, targets), start=1):
        # The same timestamp on the image and both annotation messages: Foxglove draws them on it.
        assert im["timestamp"] == da["timestamp"] == ta["timestamp"]
        assert imsg.log_time == dmsg.log_time == tmsg.log_time
        ns = im["timestamp"]["sec"] * 10**9 + im["timestamp"]["nsec"]
        assert ns == imsg.log_time
        data = base64.b64decode(im["data"])
        if fmt == "raw":
            assert (im["width"], im["height"], im["encoding"], im["step"]) == (W, H, "bgr8", 3 * W)
            img = np.frombuffer(data, np.uint8).reshape(H, W, 3)
        else:
            assert im["format"] == {"jpg": "jpeg", "png": "png"}[fmt]
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (H, W, 3)
        if fmt != "jpg":
            np.testing.assert_array_equal(img, fed[s]["img"])  # lossless
        det_boxes, truth = da["points"]
        assert det_boxes["type"] == 4 and len(det_boxes["points"]) == 16  # LINE_LIST, 2 boxes
        np.testing.assert_allclose(_box_of_segments(det_boxes["points"]), fed[s]["boxes"], atol=1.0)  # whole px
        np.testing.assert_allclose(_box_of_segments(truth["points"]), [fed[s]["truth"]], atol=0.05)
        if fed[s]["target"] is None:
            assert ta["points"] == [] and ta["texts"][0]["text"] == "idle"
        else:
            (tb,) = ta["points"]
            np.testing.assert_allclose(_box_of_segments(tb["points"]), [fed[s]["target"]], atol=0.05)
            assert ta["texts"][0]["text"] == "tracking 0.80"
    att = [b for _, b in by_topic["/companion/attitude"]]
    assert att[2]["gyro_frd_radps"] == [0.01, -0.02, 0.06] and att[0]["q_frd_to_ned"] == [1.0, 0.0, 0.0, 0.0]
    assert (att[0]["z_ned_m"], att[0]["vz_ned_mps"], att[0]["distance_bottom_m"]) == (-1.5, 0.1, None)
    assert by_topic["/companion/flight_state"][0][1]["new"] == "WAITING_FOR_TARGET"
    assert by_topic["/companion/command"][0][1]["thrust_01"] == 0.55


def _chunk_message_counts(path) -> list[tuple[int, int]]:
    """(end offset of the chunk's records incl. its message indexes, messages in it), in file order."""
    from mcap.records import DataEnd, MessageIndex

    out, n, end = [], 0, 0
    with open(path, "rb") as fh:
        for r in StreamReader(fh, emit_chunks=True).records:
            if isinstance(r, Chunk):
                if n:
                    out.append((end, n))
                n = sum(1 for x in breakup_chunk(r) if type(x).__name__ == "Message")
            if isinstance(r, (Chunk, MessageIndex)):
                end = fh.tell()
            if isinstance(r, DataEnd):
                break
    out.append((end, n))
    return out


def _library_read(path) -> tuple[list[str], Exception | None]:
    """The topics of the messages the library's streaming reader yields before it stops."""
    topics = []
    with open(path, "rb") as fh:
        try:
            for _, channel, _ in NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False):
                topics.append(channel.topic)
        except McapError as e:
            return topics, e
    return topics, None


def test_a_file_cut_by_a_kill_reads_up_to_its_last_complete_chunk(tmp_path):
    # fsync_interval_s 0.05 with pauses: the writer closes a chunk every few frames.
    rec = Recorder(tmp_path / "r", _prof(fsync_interval_s=0.05)).start()
    _flight(rec, 30, pause_s=0.02)
    rec.close()
    (path,) = sorted((tmp_path / "r").glob("*.mcap"))
    full = path.read_bytes()
    chunks = _chunk_message_counts(path)
    assert len(chunks) >= 4
    topics, err = _library_read(path)
    assert err is None and len(topics) == sum(n for _, n in chunks)
    cut = tmp_path / "cut.mcap"
    done = 0
    for i, (end, n) in enumerate(chunks[:-1]):
        done += n
        for at in (end, end + (chunks[i + 1][0] - end) // 2):  # at a chunk's end, and inside the next one
            cut.write_bytes(full[:at])
            got, err = _library_read(cut)
            assert len(got) == done and got == topics[:done] and err is not None, (i, at)
            # companion's own loader (replay) stops at the same place, in the same order
            log = load_recording(cut)
            assert log.torn_lines == 1 and log.manifest["closed"] is False
            assert [e["k"] for e in log.events] == [
                k for k in (KIND_OF_TOPIC[t] for t in got) if k != "image"]
            seqs = [e["frame_seq"] for e in log.events if e["k"] == "det"]
            assert seqs == list(range(1, len(seqs) + 1))
            assert all(e["image"] for e in log.events if e["k"] == "det")  # every image before the cut kept


def test_a_lockstep_flight_recorded_on_simulated_time_replays_exactly(tmp_path):
    """The simulator's clock starts near 0: log times are the wall clock at the first message plus
    simulated time since (never 0 / 1970), payloads keep the simulated t_s, and the replay
    re-issues every tracker call with the same results."""
    from companion.eval.replay import replay_recording
    from companion.sim.drivers.fly import fly

    t0_ns = time.time_ns()
    fly(None, "park-run", 0, perception="oracle", video=False, duration_s=1.0, out_dir=tmp_path / "sim",
        width=160, height=96, record_dir=str(tmp_path / "rec"), echo=lambda *a: None,
        overrides={"record.image_format": "raw"})  # lossless: the tracker's pixel layer sees the same pixels
    (path,) = sorted((tmp_path / "rec").glob("*.mcap"))
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        stats = reader.get_summary().statistics
        att = [(m.log_time, json.loads(m.data)["t_s"]) for _, _, m in reader.iter_messages(topics=["/companion/attitude"])]
    assert t0_ns - 10**9 < stats.message_start_time < time.time_ns()
    assert len(att) > 50
    (l0, s0), (l1, s1) = att[0], att[-1]
    assert (l1 - l0) / 1e9 == pytest.approx(s1 - s0, abs=1e-6)  # simulated seconds, on the log's time axis
    rec = load_recording(tmp_path / "rec")
    assert rec.manifest["closed"] is True
    res = replay_recording(rec)
    assert res["mode"] == "calls" and res["skipped_calls"] == 0 and res["replayed"] >= 20
    for r in res["rows"]:
        assert r["replay_state"] == r["live_state"]
        if r["live_state"] in ("tracking", "coasting"):
            np.testing.assert_allclose(r["replay_box"], r["live_box"], atol=1e-6)
    assert res["predict_max_abs_px"] < 1e-6
