"""Tracker.prepare: the template layer's work started while the detector runs (as the app's perception
stage does) gives exactly the estimates of the plain sequential update."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.config import load_profile
from companion.frames import PinholeCamera
from companion.messages import BoxPrompt, Frame
from companion.perception import build_perception
from companion.tracking import Tracker

SOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sot" / "person11"
SKIPPED = 12  # a frame prepared whose update never comes (a failed detection)


@pytest.fixture(scope="module")
def frames():
    files = sorted((SOT / "img").glob("*.jpg"))[:22]
    first = cv2.imread(str(files[0]))
    sx, sy = 960 / first.shape[1], 544 / first.shape[0]
    imgs = [cv2.resize(cv2.imread(str(f)), (960, 544), interpolation=cv2.INTER_AREA) for f in files]
    x, y, w, h = np.loadtxt(SOT / "groundtruth_rect.txt", delimiter=",", max_rows=1)
    prof = load_profile("indoor")
    perc = build_perception(prof)
    mask = np.array([x * sx, y * sy, w * sx, h * sy])
    dets = [perc.process(Frame(t_s=0.0, seq=0, image_bgr=imgs[0]))]
    for i in range(1, len(imgs)):  # the detections do not depend on prepare: computed once
        dets.append(perc.process(Frame(t_s=i / 30.0, seq=i, image_bgr=imgs[i]), mask))
    perc.detector.close()
    return prof, imgs, dets, mask


def _run(cfg, cam, imgs, dets, box, pool):
    trk = Tracker(cfg, cam)
    trk.start(imgs[0], dets[0], BoxPrompt(box))
    out = []
    for i in range(1, len(imgs)):
        t = i / 30.0
        fut = pool.submit(trk.prepare, imgs[i], t) if pool is not None else None
        if fut is not None:
            fut.result()
        trk.predict(t + 0.01, np.array([0.0, 0.02, 0.05]))  # IMU-rate predicts between: the prior moves
        if i == SKIPPED:
            continue
        est = trk.update(imgs[i], dets[i])
        out.append((est.state, est.box_xywh_px.copy(), est.score))
    return out


@pytest.mark.skipif(not SOT.is_dir(), reason="../shared/data/sot not beside the checkout")
@pytest.mark.parametrize("layers", ["shipped", "ncc", "ncc+learned", "csrt+learned"])
def test_prepare_concurrent_gives_the_sequential_estimates(frames, layers):
    prof, imgs, dets, box = frames
    cfg = prof.tracker
    if "ncc" in layers:
        cfg = cfg.model_copy(update={"template_backend": "ncc"})
    if "learned" in layers:
        cfg = cfg.model_copy(update={"lambda_dcf": 3.0})
    cam = PinholeCamera.from_config(prof.camera)
    with ThreadPoolExecutor(max_workers=1) as pool:
        seq = _run(cfg, cam, imgs, dets, box, None)
        con = _run(cfg, cam, imgs, dets, box, pool)
    # CSRT's update moves its own state: the prepared-but-never-updated frame is the one difference
    n = SKIPPED - 1 if Tracker(cfg, cam).refiner.__class__.__name__ != "NccTemplate" else len(seq)
    for (s0, b0, c0), (s1, b1, c1) in zip(seq[:n], con[:n]):
        assert s0 == s1 and np.array_equal(b0, b1) and c0 == c1
    assert len(con) == len(seq) and con[0][0].value == "tracking"


def test_prepare_is_a_no_op_when_idle():
    prof = load_profile("indoor")
    trk = Tracker(prof.tracker, PinholeCamera.from_config(prof.camera))
    trk.prepare(np.zeros((64, 64, 3), np.uint8), 0.0)
    assert trk._prepared is None


def test_a_prior_reading_layer_locates_again_when_the_prior_moved():
    """COASTING: the prior is the EKF's prediction, which the predicts between prepare and update
    move; the NCC layer then locates again with update's prior, as a plain update does."""
    from companion.config import TrackerConfig
    from companion.messages import Detections, TrackState
    from companion.tracking.template import NccTemplate

    class Recording(NccTemplate):
        def locate(self, image, prior_box):
            self.priors.append(np.array(prior_box, float))
            return super().locate(image, prior_box)

    cfg = TrackerConfig(lambda_template=3.0, template_backend="ncc", template_carry=True)
    rng = np.random.default_rng(1)
    img = np.full((240, 320, 3), 90, np.uint8)
    img[100:130, 100:120] = rng.integers(0, 255, (30, 20, 3), dtype=np.uint8)
    none = Detections(t_s=0.1, frame_seq=1, image_size_wh_px=(320, 240), boxes_xywh_px=np.zeros((0, 4), np.float32),
                      scores=np.zeros(0, np.float32), features=None)
    ests = []
    for early in (False, True):
        layer = Recording(cfg)
        layer.priors = []
        trk = Tracker(cfg, None, refiner=layer)
        trk.start(img, None, BoxPrompt(np.array([100.0, 100.0, 20.0, 30.0])))
        trk.predict(0.05, None)
        trk.state = TrackState.COASTING  # the prior is now the (moving) prediction
        trk.ekf.kf.x[4:6, 0] = (30.0, -20.0)  # px/s: each predict moves it
        if early:
            trk.prepare(img, 0.1)
        trk.predict(0.15, None)
        ests.append(trk.update(img, none))
        ests.append(layer.priors)
    (seq, seq_priors, con, con_priors) = ests
    assert len(con_priors) == len(seq_priors) + 1 and np.array_equal(con_priors[-1], seq_priors[-1])
    assert not np.array_equal(con_priors[0], con_priors[-1])
    assert seq.state == con.state and np.array_equal(seq.box_xywh_px, con.box_xywh_px)


def _run_learned(cfg, cam, imgs, dets, box, pool, lead: bool, dcf):
    """As _run, with ``lead``: a predict just past the frame's time BEFORE prepare (the real-time app,
    whose IMU-rate predicts have usually passed a frame's capture time when it is processed)."""
    trk = Tracker(cfg, cam, learned=dcf)
    trk.start(imgs[0], dets[0], BoxPrompt(box))
    out = []
    for i in range(1, len(imgs)):
        t = i / 30.0
        if lead:
            trk.predict(t + 0.002, np.array([0.01, 0.02, 0.05]))
        if pool is not None:
            pool.submit(trk.prepare, imgs[i], t).result()
        if lead:
            trk.predict(t + 0.01, np.array([0.0, 0.02, 0.05]))
        if i == SKIPPED:
            continue
        est = trk.update(imgs[i], dets[i])
        out.append((est.state, est.box_xywh_px.copy(), est.score, est.velocity_pxps.copy()))
    return out


@pytest.mark.skipif(not SOT.is_dir(), reason="../shared/data/sot not beside the checkout")
@pytest.mark.parametrize("lead", [False, True], ids=["video", "real-time"])
def test_the_learned_layers_early_look_is_used_and_changes_nothing(frames, lead):
    """prepare() also runs the learned layer's window + backbone + response (DeepDcf.look); update
    places it when its prior gives the same window.  Without predicts (video, eval, bench) and when
    the state has passed the frame's time before prepare (real time), it is used on every frame --
    one look per frame, none twice -- and the estimates are the plain update's, bit for bit."""
    from companion.tracking.learned import DeepDcf

    class Counting(DeepDcf):
        looks = 0

        def look(self, image_bgr, prior_box):
            self.looks += 1
            return super().look(image_bgr, prior_box)

    prof, imgs, dets, box = frames
    cam = PinholeCamera.from_config(prof.camera)
    seq_dcf, con_dcf = Counting(), Counting()
    with ThreadPoolExecutor(max_workers=1) as pool:
        seq = _run_learned(prof.tracker, cam, imgs, dets, box, None, lead, seq_dcf)
        con = _run_learned(prof.tracker, cam, imgs, dets, box, pool, lead, con_dcf)
    n = SKIPPED - 1  # CSRT saw the prepared-but-never-updated frame: it differs after it
    for (s0, b0, c0, v0), (s1, b1, c1, v1) in zip(seq[:n], con[:n]):
        assert s0 == s1 and np.array_equal(b0, b1) and c0 == c1 and np.array_equal(v0, v1)
    assert seq_dcf.looks == len(seq) and con_dcf.looks == len(imgs) - 1  # the skipped frame was prepared


@pytest.mark.skipif(not SOT.is_dir(), reason="../shared/data/sot not beside the checkout")
def test_close_joins_the_learned_layers_thread(frames):
    """prepare() runs the learned layer in a thread of its own; close() joins it (the perception
    stage closes the tracker when it ends), and a later prepare() starts a new one."""
    import threading

    prof, imgs, dets, box = frames
    trk = Tracker(prof.tracker, PinholeCamera.from_config(prof.camera))
    assert trk.learned is not None  # the shipped profile has the learned layer
    trk.start(imgs[0], dets[0], BoxPrompt(box))

    def alive():
        return [t for t in threading.enumerate() if t.name.startswith("tracker-learned") and t.is_alive()]

    for i in (1, 2):
        trk.prepare(imgs[i], i / 30.0)
        trk.update(imgs[i], dets[i])
    assert alive()
    trk.close()
    assert not alive()
    trk.prepare(imgs[3], 3 / 30.0)
    assert trk.update(imgs[3], dets[3]).state is not None
    trk.close()
    assert not alive()
