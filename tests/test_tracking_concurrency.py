"""The template layer's pixel work never blocks the IMU-rate predict (tracker two-phase update).

A deliberately slow but honest template backend (real NCC over the frame, repeated) runs inside
``Tracker.update`` in a worker thread.  It keeps working until the main thread has completed its
predicts (or a long timeout): if ``predict`` waited for the update, the predicts could only run
after the pixel work, i.e. after that timeout, and the test fails on the ordering, not on timing.
A loose per-call bound (far below the slow backend's duration) documents "never blocked".
"""

import threading
import time

import numpy as np

from companion.config import TrackerConfig
from companion.messages import Detections, PointPrompt, TrackState
from companion.tracking import Tracker
from companion.tracking.template import NccTemplate

RNG = np.random.default_rng(5)
TEX = np.repeat(np.repeat(RNG.integers(0, 255, (6, 4, 3), dtype=np.uint8), 5, 0), 5, 1)


def _image(x, y):
    img = np.full((240, 320, 3), 90, np.uint8)
    img[y:y + 30, x:x + 20] = TEX
    return img


class SlowNcc(NccTemplate):
    """NCC that re-runs its (real) search until released -- a stand-in for a slow CSRT frame."""

    def __init__(self, cfg, release: threading.Event, max_s: float = 10.0):
        super().__init__(cfg)
        self.release, self.max_s = release, max_s
        self.started = threading.Event()
        self.finished_by_timeout = False
        self.passes = 0

    def locate(self, image, prior_box):
        self.started.set()
        t0 = time.monotonic()
        while True:
            out = super().locate(image, prior_box)
            self.passes += 1
            if self.release.is_set():
                return out
            if time.monotonic() - t0 > self.max_s:
                self.finished_by_timeout = True
                return out


def _started_slow_tracker():
    """A tracker with the slow template layer, started on a 20x30 box at (100, 100)."""
    cfg = TrackerConfig(lambda_template=3.0, template_backend="ncc", template_carry=True)
    release = threading.Event()
    layer = SlowNcc(cfg, release)
    tr = Tracker(cfg, None, refiner=layer)
    box = np.array([[100, 100, 20, 30]], np.float32)
    tr.start(_image(100, 100), Detections(0.0, 0, (320, 240), box, np.ones(1, np.float32)), PointPrompt(110, 115))
    return tr, layer, release, box


def test_predict_runs_while_a_slow_template_update_is_in_progress():
    tr, layer, release, box = _started_slow_tracker()
    assert layer.ready and tr.state == TrackState.TRACKING

    moved = np.array([[104, 100, 20, 30]], np.float32)
    result = {}

    def worker():
        result["est"] = tr.update(_image(104, 100), Detections(0.1, 1, (320, 240), moved, np.ones(1, np.float32)))

    th = threading.Thread(target=worker)
    th.start()
    assert layer.started.wait(5.0)
    durations, seqs = [], []
    for k in range(50):  # 0.5 s of 100 Hz predicts, all while the update's pixel work runs
        t0 = time.perf_counter()
        est = tr.predict(0.1 + 0.01 * (k + 1), np.zeros(3))
        durations.append(time.perf_counter() - t0)
        seqs.append(est.call_seq)
        assert est.state == TrackState.TRACKING
    assert th.is_alive(), "the update finished by itself: the test did not overlap it with predicts"
    release.set()
    th.join(15.0)
    assert not th.is_alive()
    assert not layer.finished_by_timeout  # predicts did not wait for the pixel work
    assert max(durations) < 0.05, max(durations)  # ms-scale; the slow locate ran for >= 0.5 s
    # The commit after the concurrent predicts is still correct: the frame (t = 0.1) is fused at its
    # own time and the chosen box is the moved target.
    est = result["est"]
    assert est.state == TrackState.TRACKING
    np.testing.assert_allclose(est.measured_box_xywh_px[:2], [104, 100], atol=2.0)
    # call_seq orders the calls as they took effect: the update, issued first, committed after the
    # predicts, and the next call comes after it
    assert seqs == list(range(seqs[0], seqs[0] + 50)) and est.call_seq == seqs[-1] + 1
    later = tr.predict(0.7, np.zeros(3))
    assert later.call_seq == est.call_seq + 1 and abs(later.box_xywh_px[0] - 104) < 6.0


def test_release_during_the_pixel_work_drops_the_commit():
    tr, layer, release, box = _started_slow_tracker()
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("est", tr.update(_image(100, 100), Detections(0.1, 1, (320, 240), box, np.ones(1, np.float32)))))
    th.start()
    assert layer.started.wait(5.0)
    gone = tr.release()  # the operator lets go while the frame is being processed
    release.set()
    th.join(15.0)
    assert tr.state == TrackState.IDLE  # the stale update did not resurrect the target
    assert out["est"].state == TrackState.IDLE and gone.state == TrackState.IDLE
    assert out["est"].call_seq == gone.call_seq + 1  # its dropped commit took effect after the release


def test_a_start_during_the_pixel_work_waits_for_it_and_the_decisions_have_no_threads():
    """A start issued while an update's pixel work runs waits for that update (the pixel lock), then
    holds: the old target's frame neither overwrites nor teaches the new one.  The decisions
    (core.py, pixels.py, choice.py) are plain synchronous code: the wrapper (tracker.py) is the
    one module with threads and locks."""
    import inspect

    from companion.messages import BoxPrompt
    from companion.tracking import choice, core, pixels

    for mod in (core, pixels, choice):
        src = inspect.getsource(mod)
        assert "import threading" not in src and "concurrent" not in src, mod.__name__
    tr, layer, release, box = _started_slow_tracker()
    out = {}
    moved = np.array([[104, 100, 20, 30]], np.float32)
    th = threading.Thread(target=lambda: out.setdefault("est", tr.update(_image(104, 100), Detections(0.1, 1, (320, 240), moved, np.ones(1, np.float32)))))
    th.start()
    assert layer.started.wait(5.0)
    starter = threading.Thread(target=lambda: out.setdefault("new", tr.start(None, None, BoxPrompt(np.array([200.0, 50.0, 20.0, 30.0])))))
    starter.start()
    time.sleep(0.2)
    assert starter.is_alive() and th.is_alive()  # the start waits for the update in flight
    release.set()
    th.join(15.0)
    starter.join(15.0)
    assert not th.is_alive() and not starter.is_alive()
    assert out["est"].state == TrackState.TRACKING and out["new"].state == TrackState.TRACKING
    assert tr._pending_learn is None
    np.testing.assert_array_equal(tr.predict(0.0, None).box_xywh_px, [200.0, 50.0, 20.0, 30.0])
