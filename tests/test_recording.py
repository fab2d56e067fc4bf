"""Flight recording and replay.

A short flight (tests/flight_driver.py: real oracle perception, real Tracker, real Recorder, in real
time) is killed with SIGTERM mid-flight; its recording must replay completely up to the kill and
reproduce the live tracker's boxes.  Plus: rotation, subsampling, drops instead of blocking, a
segment cut mid-chunk, and bad recordings.  (The MCAP format itself, read back with the mcap
library's readers: tests/test_flightlog.py.)
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from companion.config import load_profile
from companion.messages import Frame
from companion.operator.recorder import Recorder, RecorderError
from companion.eval.replay import ReplayError, load_recording, replay_recording, run_replay, score

DRIVER = Path(__file__).with_name("flight_driver.py")


def fly_and_kill(rec_dir: Path, *extra: str, kill_after_frames: int = 45) -> tuple[dict[int, float], float]:
    """Run the driver, SIGTERM it once it has processed ``kill_after_frames``.
    Returns {seq: monotonic time the live run finished it} and the time of the kill."""
    p = subprocess.Popen([sys.executable, str(DRIVER), str(rec_dir), *extra], stdout=subprocess.PIPE, text=True)
    done: dict[int, float] = {}
    kill_t = 0.0
    deadline = time.monotonic() + 120
    try:
        for line in p.stdout:
            if line.startswith("processed "):
                _, seq, t = line.split()
                done[int(seq)] = float(t)
                if int(seq) >= kill_after_frames:
                    kill_t = time.monotonic()
                    p.send_signal(signal.SIGTERM)
                    break
            assert time.monotonic() < deadline, "driver too slow"
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    return done, kill_t


@pytest.mark.parametrize("graceful", [False, True], ids=["sigterm-default-kill", "sigterm-graceful"])
def test_sigterm_mid_flight_replays_up_to_the_kill_and_reproduces_the_boxes(tmp_path, graceful):
    rec_dir = tmp_path / "rec"
    done, kill_t = fly_and_kill(rec_dir, *(["--graceful"] if graceful else []))
    last = max(done)
    assert last >= 45
    rec = load_recording(rec_dir)
    assert rec.manifest["closed"] is graceful  # a hard kill never got to close it
    assert rec.manifest["profile"]["perception"]["backend"] == "oracle"
    res = replay_recording(rec)
    seqs = [r["seq"] for r in res["rows"]]
    # Complete up to the kill: every frame from the first, in order, none missing.  A graceful stop
    # keeps every frame the live run finished; the default SIGTERM action (instant death) may lose
    # only what the writer thread had not yet taken: frames finished in the last fraction of a second.
    assert seqs == list(range(1, len(seqs) + 1))
    if graceful:
        assert seqs[-1] >= last
    else:
        assert all(s in seqs for s, t in done.items() if t < kill_t - 0.5)
        print(f"hard kill: {last - seqs[-1]} finished frame(s) lost, {kill_t - done[seqs[-1]]:.3f} s before the kill")
    assert res["missing_images"] == 0 and res["selections"] == 1
    # The live tracker's boxes, reproduced: same state every frame, same box to float precision.
    tracked = [r for r in res["rows"] if r["live_state"] == "tracking"]
    assert len(tracked) >= 30
    for r in res["rows"][:-1]:  # the very last row may lack its trailing predicts (cut by the kill)
        assert r["replay_state"] == r["live_state"], r
        if r["live_state"] in ("tracking", "coasting"):
            np.testing.assert_allclose(r["replay_box"], r["live_box"], atol=1e-6)
    m = score(res)
    assert m["agreement"]["state_agreement"] >= (len(seqs) - 1) / len(seqs)
    assert m["agreement"]["mean_iou_where_both"] > 0.999
    assert m["replay_vs_truth"]["mean_iou"] == pytest.approx(m["live_vs_truth"]["mean_iou"], abs=0.02)


def test_replay_cli_writes_metrics_csv_and_video(tmp_path):
    rec_dir = tmp_path / "rec"
    r = subprocess.run([sys.executable, str(DRIVER), str(rec_dir), "--frames", "25", "--image-format", "png"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(rec_dir), "--out", str(out), "--render"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["replayed"] == 25 and summary["closed"] is True
    m = json.loads((out / "replay.json").read_text())
    for key in ("replay_vs_live", "replay_vs_truth", "live_vs_truth"):
        assert 0.0 <= m[key]["success_auc"] <= 1.0 and len(m[key]["success_curve"]) == 21
    # The same files as `companion eval`, once with the live boxes and once with the truth as annotation.
    for sub, trackers in (("vs_live", {"replay"}), ("vs_truth", {"replay", "live"})):
        em = json.loads((out / sub / "metrics.json").read_text())
        assert set(em["mean"]) == trackers and set(em["sequences"]) == {"rec"}
        assert em["sequences"]["rec"]["replay"]["frames"] == 25
        for f in ("summary.md", "success.png", "precision.png", "render/rec.mp4"):
            assert (out / sub / f).stat().st_size > 500, f
    assert json.loads((out / "vs_live" / "metrics.json").read_text())["mean"]["replay"]["mean_iou"] > 0.999
    lines = (out / "boxes.csv").read_text().splitlines()
    assert lines[0].startswith("seq,t_s,live_state") and len(lines) == 26
    # Replay with another profile (here: another oracle noise) still runs and scores.
    other = tmp_path / "other.toml"
    other.write_text(f'extends = "{Path(__file__).resolve().parents[1] / "profiles" / "indoor.toml"}"\n'
                     '[perception]\nbackend = "oracle"\noracle_noise_px = 4.0\n'
                     '[camera]\nwidth_px = 320\nheight_px = 240\ncx_px = 160.0\ncy_px = 120.0\n')
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(rec_dir), "--profile", str(other),
                        "--out", str(tmp_path / "out2")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["replayed"] == 25


def _prof(**rec):
    return load_profile("indoor").with_overrides({f"record.{k}": v for k, v in rec.items()})


def _frame(seq: int) -> Frame:
    img = np.full((48, 64, 3), seq % 255, np.uint8)
    return Frame(t_s=float(seq), seq=seq, image_bgr=img)


def test_rotation_subsampling_and_a_cut_segment(tmp_path):
    from companion.messages import Detections

    rec = Recorder(tmp_path / "r", _prof(rotate_mb=0.01, frame_every=3)).start()
    for s in range(1, 61):
        f = _frame(s)
        rec.on_frame(f)
        rec.on_detections(f, Detections.empty(f.t_s, s, (64, 48)))
    rec.close()
    segs = sorted((tmp_path / "r").glob("flight-*.mcap"))
    assert len(segs) >= 2  # rotated past 10 kB
    loaded = load_recording(tmp_path / "r")
    assert loaded.torn_lines == 0 and loaded.manifest["closed"] is True
    dets = [e for e in loaded.events if e["k"] == "det"]
    assert [e["frame_seq"] for e in dets] == list(range(1, 61))
    assert [e["frame_seq"] for e in dets if e["image"]] == list(range(1, 61, 3))  # every 3rd processed frame
    assert loaded.manifest["counts"]["det"] == 60 and loaded.manifest["counts"]["image"] == 20
    assert loaded.manifest["segments"] == len(segs)
    # What a kill mid-write leaves: the last segment cut inside a chunk, no summary, no closing
    # metadata.  Everything before the cut chunk is still read, in order.
    from mcap.reader import make_reader

    with open(segs[-1], "rb") as fh:
        last = make_reader(fh).get_summary().chunk_indexes[-1]
    data = segs[-1].read_bytes()
    segs[-1].write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    cut = load_recording(tmp_path / "r")
    assert cut.torn_lines == 1 and cut.manifest["closed"] is False
    seqs = [e["frame_seq"] for e in cut.events if e["k"] == "det"]
    assert seqs == list(range(1, len(seqs) + 1)) and len(seqs) >= 60 - 10


def test_full_queue_drops_and_counts_never_blocks(tmp_path):
    rec = Recorder(tmp_path / "r", _prof(max_pending_frames=2), queue_max=5)  # writer not started
    from companion.messages import Detections

    for s in range(1, 11):
        f = _frame(s)
        rec.on_detections(f, Detections.empty(f.t_s, s, (64, 48)))  # returns at once, writer or not
    assert rec.dropped["det"] == 5
    assert rec.dropped["image"] == 8  # only 2 images may wait for the writer


def test_bad_recordings(tmp_path):
    with pytest.raises(ReplayError, match="no flight-"):
        load_recording(tmp_path)
    (tmp_path / "flight-00000.mcap").write_bytes(b"{broken")
    with pytest.raises(ReplayError, match="not an MCAP file"):
        load_recording(tmp_path)
    from mcap.writer import Writer

    other = tmp_path / "other.mcap"  # a valid MCAP file from someone else
    with open(other, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(ReplayError, match="format"):
        run_replay(other)
    rec = Recorder(tmp_path / "x", _prof()).start()
    rec.close()
    with pytest.raises(RecorderError, match="already holds"):
        Recorder(tmp_path / "x", _prof()).start()
    r = subprocess.run([sys.executable, "-m", "companion", "replay", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no such recording" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["app-sigterm", "app-crash-sigkill"])
def test_real_app_in_the_simulator_recorded_killed_and_replayed(tmp_path, sig):
    """The real App (MAVSDK, simulator peer, oracle perception, Tracker, VisualController) with
    attach_operator(--record): prompt over the API, fly OFFBOARD, kill it mid-flight, replay."""
    from companion.operator.client import call
    from operator_harness import Flight, free_port, write_profile

    # Lossless frames: the tracker's pixel template layer (on in the shipped profiles) must see the
    # same pixels again for the replayed boxes to be the live ones (JPEG moves them by ~0.2 px).
    prof = write_profile(tmp_path / "p.toml", free_port(), record={"image_format": "raw", "fsync_interval_s": 0.2})
    rec_dir = tmp_path / "rec"
    with Flight(tmp_path, prof, record_dir=rec_dir) as f:
        st = f.wait(lambda: (s := f.status()) and s["flight_state"] == "WAITING_FOR_TARGET"
                    and s["detections_xywh_px"] and s, 90, "detections")
        b = st["detections_xywh_px"][0]
        code, j = call(f.url, "/api/prompt", {"x": b[0] + b[2] / 2, "y": b[1] + b[3] / 2})
        assert code == 202, j
        f.wait(lambda: f.status()["flight_state"] in ("OFFBOARD_TRACKING", "COASTING"), 30, "OFFBOARD")
        n0 = f.status()["counters"]["frames"]
        time.sleep(2.0)  # mid-flight, and at least 25 frames processed in flight (a busy host does fewer per second)
        f.wait(lambda: f.status()["counters"]["frames"] >= n0 + 25, 30, "25 frames processed in flight")
        kill_t = time.monotonic()
        rc = f.stop_app(sig)
        if sig == signal.SIGTERM:
            assert rc == 0
            f.wait(lambda: f.mock_state()["mode"] == "HOLD", 10, "HOLD after SIGTERM")
    rec = load_recording(rec_dir)
    assert rec.manifest["closed"] is (sig == signal.SIGTERM)
    states = [e["new"] for e in rec.events if e["k"] == "state"]
    assert "OFFBOARD_TRACKING" in states
    if sig == signal.SIGTERM:
        assert states[-1] == "DONE"  # recorded to the very end of the shutdown
    last_t = max(e["t_s"] for e in rec.events if isinstance(e.get("t_s"), float))
    assert last_t > kill_t - 0.5  # a crash loses at most the last fraction of a second
    res = replay_recording(rec)
    assert res["mode"] == "calls" and res["skipped_calls"] == 0 and res["missing_images"] == 0
    assert res["selections"] == 1 and res["replayed"] >= 20, {k: v for k, v in res.items() if k != "rows"}
    # Every tracker call of the live run was re-issued; every box reproduced.
    live_updates = [e for e in rec.events if e["k"] == "trk" and e["op"] in ("update", "select_point")]
    assert res["replayed"] == len(live_updates)
    for r in res["rows"]:
        assert r["replay_state"] == r["live_state"], r
        np.testing.assert_allclose(r["replay_box"], r["live_box"], atol=1e-6)
    assert res["predicts"] > 100 and res["predict_max_abs_px"] < 1e-6
    m = score(res)
    assert m["agreement"]["state_agreement"] == 1.0 and m["replay_vs_truth"]["frames"] == res["replayed"]


@pytest.mark.slow
def test_lossless_recording_of_the_embedded_detector_replays_exactly(tmp_path):
    """raw frames: the weight-free detector sees the same pixels again, so the replayed boxes are the
    live ones exactly (JPEG frames change MSER's proposals: about 0.75 mean IoU measured here)."""
    rec_dir = tmp_path / "rec"
    r = subprocess.run([sys.executable, str(DRIVER), str(rec_dir), "--frames", "20", "--backend", "embedded",
                        "--image-format", "raw"], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    res = replay_recording(load_recording(rec_dir))
    assert res["replayed"] == 20 and res["perception"] == "embedded"
    tracked = [r for r in res["rows"] if r["live_state"] == "tracking"]
    assert len(tracked) >= 10
    for r in res["rows"]:
        assert r["replay_state"] == r["live_state"]
        np.testing.assert_allclose(r["replay_box"], r["live_box"], atol=1e-6)


def test_the_tap_records_a_plain_tracker_under_the_recorded_names():
    """start(image, detections, prompt) is recorded as select_point / select_box (the names every
    recording has used, so old and new replay alike), update(image, detections) as update; a
    tracker that does not count its calls (call_seq -1, release -> None) is recorded without call_seq."""
    from companion.messages import BoxPrompt, Detections, PointPrompt, TargetEstimate, TrackState
    from companion.operator.tap import RecordingTracker

    est = TargetEstimate(t_s=0.0, state=TrackState.IDLE, box_xywh_px=np.full(4, np.nan), velocity_pxps=np.zeros(2))

    class Plain:  # a TargetTracker of its own
        def __init__(self):
            self.calls = []

        def start(self, image_bgr, detections, prompt):
            self.calls.append(("start", image_bgr is not None, prompt))
            return est

        def predict(self, t_s, gyro_frd_radps):
            return est

        def update(self, image_bgr, detections):
            self.calls.append(("update", image_bgr is not None))
            return est

        def release(self):
            pass

    class Rec:
        def __init__(self):
            self.events = []

        def on_tracker_call(self, ev):
            self.events.append(ev)

    inner, rec = Plain(), Rec()
    trk = RecordingTracker(inner, rec)
    d = Detections.empty(0.5, 7, (64, 48))
    img = np.zeros((48, 64, 3), np.uint8)
    trk.start(img, d, PointPrompt(3.0, 4.0))
    trk.update(None, d)
    trk.start(None, None, BoxPrompt((1.0, 2.0, 3.0, 4.0)))
    trk.release()
    assert inner.calls == [("start", True, PointPrompt(3.0, 4.0)), ("update", False),
                           ("start", False, BoxPrompt((1.0, 2.0, 3.0, 4.0)))]
    ops = [(e["op"], e.get("image")) for e in rec.events]
    assert ops == [("select_point", True), ("update", False), ("select_box", False), ("release", None)]
    assert (rec.events[0]["x_px"], rec.events[0]["y_px"], rec.events[0]["frame_seq"]) == (3.0, 4.0, 7)
    assert rec.events[2]["box_xywh_px"] == [1.0, 2.0, 3.0, 4.0] and rec.events[2]["frame_seq"] is None
    assert not any("call_seq" in e for e in rec.events)


def test_call_schedule_puts_the_calls_in_the_order_they_took_effect():
    from companion.operator.tap import call_schedule

    def trk(seq, op="predict"):
        return {"k": "trk", "op": op} if seq is None else {"k": "trk", "op": op, "call_seq": seq}

    det = {"k": "det", "frame_seq": 1}
    # written: det, predict 2, update 1 (returned late), predict 3; predict 5 before a lost 4
    ev = [det, trk(2), trk(1, "update"), trk(3), trk(5), {"k": "imu"}]
    sched = call_schedule(ev)
    assert {i: [c["call_seq"] for c in cs] for i, cs in sched.items()} == {2: [1, 2], 3: [3], 4: [5]}
    # a format /2 recording (no call_seq, written in effect order): each call at its own event
    old = [det, trk(None, "update"), trk(None), trk(None, "mask")]
    assert {i: [c["op"] for c in cs] for i, cs in call_schedule(old).items()} == {1: ["update"], 2: ["predict"], 3: ["mask"]}


class _Stamps:
    """The recording tap's recorder, which holds the update's event back until the test has made
    (and recorded) predicts: a return that comes after calls which took effect later."""

    def __init__(self, recorder):
        import threading

        self.recorder, self.returned, self.go = recorder, threading.Event(), threading.Event()

    def on_tracker_call(self, ev):
        if ev["op"] == "update":
            self.returned.set()
            assert self.go.wait(10.0)
        self.recorder.on_tracker_call(ev)


def test_calls_returning_out_of_order_replay_in_the_order_they_took_effect(tmp_path):
    """A real Tracker behind the recording decorator, an update in a worker thread that returns
    only after predicts made meanwhile (after its commit) were recorded: the recording's written
    order is not the order the calls changed the state, and the replay, sorting by call_seq,
    reproduces every live result exactly (in the written order the predicts would miss the update).
    The update takes a prepare() of its frame, as in the app; a frame prepared and never updated
    (its detection failed) moved the template layer unseen, and the replay counts it."""
    import threading

    from companion.config import TrackerConfig
    from companion.messages import Detections, PointPrompt
    from companion.operator.tap import RecordingTracker
    from companion.tracking import Tracker

    cfg = TrackerConfig(lambda_template=3.0, template_backend="ncc", template_carry=True)
    rng = np.random.default_rng(3)
    bg = rng.integers(0, 120, (240, 320, 3), dtype=np.uint8)
    tex = rng.integers(120, 255, (30, 20, 3), dtype=np.uint8)
    frames, dets = {}, {}
    for seq, x in ((1, 100), (2, 104), (3, 108)):
        img = bg.copy()
        img[100:130, x:x + 20] = tex
        frames[seq] = Frame(t_s=0.1 * seq, seq=seq, image_bgr=img, truth_box_xywh_px=(x, 100.0, 20.0, 30.0))
        dets[seq] = Detections(0.1 * seq, seq, (320, 240), np.array([[x, 100, 20, 30]], np.float32), np.ones(1, np.float32))
    recorder = Recorder(tmp_path / "r", _prof(image_format="raw")).start()
    gate = _Stamps(recorder)
    trk = RecordingTracker(Tracker(cfg, None), gate)
    recorder.on_detections(frames[1], dets[1])
    trk.start(frames[1].image_bgr, dets[1], PointPrompt(110.0, 115.0))
    trk.predict(0.15, np.zeros(3))
    trk.prepare(frames[2].image_bgr, frames[2].t_s)  # while the detector runs
    recorder.on_detections(frames[2], dets[2])
    worker = threading.Thread(target=trk.update, args=(frames[2].image_bgr, dets[2]))
    worker.start()
    assert gate.returned.wait(10.0)  # committed and returned, not yet recorded
    live = [trk.predict(0.2 + 0.01 * k, np.array([0.0, 0.0, 0.1])) for k in range(1, 6)]
    gate.go.set()
    worker.join(10.0)
    trk.prepare(frames[1].image_bgr, 0.25)  # a frame at 0.25 s whose detection failed: never updated
    recorder.on_detections(frames[3], dets[3])
    trk.update(frames[3].image_bgr, dets[3])
    recorder.close()

    rec = load_recording(tmp_path / "r")
    written = [e["call_seq"] for e in rec.events if e["k"] == "trk" and e["op"] != "prepare"]
    assert written == [1, 2, 4, 5, 6, 7, 8, 3, 9]  # the update (3) written after the later predicts

    class Recorded:  # the live detections again (the replay's perception)
        name = "recorded"

        def process(self, frame, mask_box_xywh_px=None, full_search=False):
            return dets[frame.seq]

    res = replay_recording(rec, perception=Recorded(), tracker=Tracker(cfg, None))
    assert res["mode"] == "calls" and res["replayed"] == 3 and res["skipped_calls"] == 0
    assert res["prepared_not_updated"] == 1
    for r in res["rows"]:
        assert r["replay_state"] == r["live_state"] == "tracking"
        assert r["replay_box"] == r["live_box"]
    assert res["predicts"] == 6 and res["predict_max_abs_px"] == 0.0
    assert live[-1].box_xywh_px[0] > 103  # the predicts came from the updated state
    for e in rec.events:  # the same calls in their written order: the predicts miss the update
        e.pop("call_seq", None)
    assert replay_recording(rec, perception=Recorded(), tracker=Tracker(cfg, None))["predict_max_abs_px"] > 1.0
