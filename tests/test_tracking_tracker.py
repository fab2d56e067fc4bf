"""The tracker: initialisation, association among distractors, coasting, re-acquisition, LOST, bad inputs."""

import numpy as np

from companion.config import TrackerConfig
from companion.messages import BoxPrompt, Detections, PointPrompt, TrackState
from companion.protocols import TargetTracker
from companion.tracking import Tracker

RNG = np.random.default_rng(1)
D = 32
F_TARGET = RNG.normal(size=D)
F_TARGET /= np.linalg.norm(F_TARGET)


def _feat(base=None, noise=0.05):
    f = (RNG.normal(size=D) if base is None else base + noise * RNG.normal(size=D))
    return f / np.linalg.norm(f)


def _dets(t, seq, boxes, feats=None, size=(640, 480), target_feature=None, mask_box=None):
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    f = None if feats is None else np.asarray(feats, np.float32).reshape(len(b), -1)
    return Detections(t_s=t, frame_seq=seq, image_size_wh_px=size, boxes_xywh_px=b,
                      scores=np.ones(len(b), np.float32), features=f, target_feature=target_feature,
                      mask_box_xywh_px=mask_box)


def _target(k):  # moves right 4 px per frame
    return np.array([100.0 + 4 * k, 200.0, 40.0, 60.0])


def test_protocol_and_point_selection():
    tr = Tracker(TrackerConfig(), None)
    assert isinstance(tr, TargetTracker)
    boxes = [[10, 10, 20, 20], _target(0), [300, 300, 50, 50]]
    est = tr.start(None, _dets(0.0, 0, boxes), PointPrompt(125.0, 225.0))
    assert est.state == TrackState.TRACKING
    np.testing.assert_allclose(est.box_xywh_px, _target(0))
    assert tr.mask_box() is not None


def test_start_takes_a_tracker_prompt_only():
    """One face: start(image, detections, prompt) with a PointPrompt / BoxPrompt (the operator's
    inbox's own types), nothing else."""
    import pytest

    from companion.io import prompt as operator_prompt

    assert operator_prompt.PointPrompt is PointPrompt and operator_prompt.BoxPrompt is BoxPrompt
    tr = Tracker(TrackerConfig(), None)
    for bad in ((125.0, 225.0), operator_prompt.Release(), None):
        with pytest.raises(TypeError, match="not a tracker prompt"):
            tr.start(None, _dets(0.0, 0, [_target(0)]), bad)
    assert not hasattr(tr, "select_point") and not hasattr(tr, "select_box")
    assert tr.start(None, _dets(0.0, 0, [_target(0)]), BoxPrompt(tuple(_target(0)))).state == TrackState.TRACKING


def test_bad_prompts_and_inputs_give_defined_results():
    tr = Tracker(TrackerConfig(), None)
    assert tr.start(None, _dets(0.0, 0, [[10, 10, 20, 20]]), PointPrompt(700.0, 10.0)).state == TrackState.IDLE  # outside
    assert tr.start(None, _dets(0.0, 0, [[10, 10, 20, 20]]), PointPrompt(-1.0, 10.0)).state == TrackState.IDLE
    assert tr.start(None, _dets(0.0, 0, [[10, 10, 20, 20]]), PointPrompt(float("nan"), 10.0)).state == TrackState.IDLE
    assert tr.start(None, Detections.empty(0.0, 0, (640, 480)), PointPrompt(10.0, 10.0)).state == TrackState.IDLE
    assert tr.start(None, _dets(0.0, 0, [[np.nan, 10, 20, 20]]), PointPrompt(10.0, 10.0)).state == TrackState.IDLE
    assert tr.mask_box() is None
    assert tr.update(None, _dets(0.1, 1, [[10, 10, 20, 20]])).state == TrackState.IDLE
    assert tr.predict(0.2, np.zeros(3)).state == TrackState.IDLE
    assert tr.start(None, None, BoxPrompt(np.array([np.nan, 0, 1, 1]))).state == TrackState.IDLE
    assert tr.start(None, None, BoxPrompt(np.array([0, 0, -1, 1]))).state == TrackState.IDLE
    # Tracking: NaN boxes are never chosen, empty detections coast, NaN gyro is ignored.
    tr.start(None, _dets(0.0, 0, [_target(0)]), BoxPrompt(_target(0)))
    est = tr.update(None, _dets(0.1, 1, [[np.nan, np.nan, np.nan, np.nan], _target(1)]))
    assert est.state == TrackState.TRACKING
    np.testing.assert_allclose(est.measured_box_xywh_px, _target(1))
    est = tr.update(None, Detections.empty(0.2, 2, (640, 480)))
    assert est.state == TrackState.COASTING and est.measured_box_xywh_px is None
    est = tr.predict(0.25, np.array([np.nan, 0.0, 0.0]))
    assert np.all(np.isfinite(est.box_xywh_px))
    # Features of the wrong shape are ignored rather than raising.
    bad = Detections(t_s=0.3, frame_seq=3, image_size_wh_px=(640, 480), boxes_xywh_px=np.array([_target(3)], np.float32),
                     scores=np.ones(1, np.float32), features=np.ones((5, 3), np.float32))
    assert tr.update(None, bad).state in (TrackState.TRACKING, TrackState.COASTING)
    tr.release()
    assert tr.mask_box() is None and tr.predict(1.0, None).state == TrackState.IDLE


def test_tracks_among_distractors_with_jitter_and_misses():
    tr = Tracker(TrackerConfig(), None)
    d0 = _dets(0.0, 0, [_target(0), [400, 100, 40, 60]], [_feat(F_TARGET), _feat()])
    tr.start(None, d0, PointPrompt(120.0, 230.0))
    hits = 0
    for k in range(1, 40):
        t = 0.1 * k
        tr.predict(t - 0.05, None)
        tb = _target(k) + RNG.normal(scale=1.5, size=4) * [1, 1, 0.5, 0.5]
        boxes = [tb, _target(k) + [45, 0, 0, 0], [400, 100, 40, 60]]  # a look-alike right beside
        feats = [_feat(F_TARGET), _feat(), _feat()]
        if k % 7 == 0:  # detector missed the target
            boxes, feats = boxes[1:], feats[1:]
        est = tr.update(None, _dets(t, k, boxes, feats))
        if k % 7 and est.state == TrackState.TRACKING:
            assert np.abs(est.measured_box_xywh_px[0] - _target(k)[0]) < 10
            hits += 1
    assert hits >= 30
    assert est.state == TrackState.TRACKING


def test_hidden_target_is_coasted_then_reacquired_by_appearance():
    cfg = TrackerConfig(coast_timeout_s=2.0)
    tr = Tracker(cfg, None)
    tr.start(None, _dets(0.0, 0, [_target(0)], [_feat(F_TARGET)]), PointPrompt(120.0, 230.0))
    for k in range(1, 10):
        tr.update(None, _dets(0.1 * k, k, [_target(k), [500, 50, 40, 60]], [_feat(F_TARGET), _feat()]))
    # Hidden for 8 frames (0.8 s): a distractor stays visible.
    for k in range(10, 18):
        est = tr.update(None, _dets(0.1 * k, k, [[500, 50, 40, 60]], [_feat()]))
        assert est.state == TrackState.COASTING
        assert est.since_update_s > 0
    # It reappears off its predicted path (no IOU with the prediction), beside a look-alike
    # distractor that does overlap the prediction: appearance decides.
    pred = tr.predict(1.8, None).box_xywh_px
    reappear = pred + [60.0, 30.0, 0, 0]
    decoy = pred + [5.0, 0.0, 0, 0]
    est = tr.update(None, _dets(1.8, 18, [decoy, reappear], [_feat(), _feat(F_TARGET)]))
    assert est.state == TrackState.TRACKING
    np.testing.assert_allclose(est.measured_box_xywh_px, reappear)


def test_lost_after_timeout_and_reacquired_anywhere():
    tr = Tracker(TrackerConfig(coast_timeout_s=1.0), None)
    tr.start(None, _dets(0.0, 0, [_target(0)], [_feat(F_TARGET)]), PointPrompt(120.0, 230.0))
    tr.update(None, _dets(0.1, 1, [_target(1)], [_feat(F_TARGET)]))
    assert tr.update(None, Detections.empty(0.5, 2, (640, 480))).state == TrackState.COASTING
    assert tr.predict(1.0, None).state == TrackState.COASTING
    assert tr.predict(1.2, None).state == TrackState.LOST  # 1.1 s since the last association
    assert tr.update(None, _dets(1.3, 3, [[600, 20, 10, 10]], [_feat()])).state == TrackState.LOST  # not it
    far = np.array([20.0, 400.0, 40.0, 60.0])
    est = tr.update(None, _dets(1.4, 4, [[600, 20, 10, 10], far], [_feat(), _feat(F_TARGET)]))
    assert est.state == TrackState.TRACKING
    np.testing.assert_allclose(est.measured_box_xywh_px, far)


def test_masked_refeed_feeds_the_memory():
    tr = Tracker(TrackerConfig(memory_alpha=0.5), None)
    tr.start(None, _dets(0.0, 0, [_target(0)], [_feat(F_TARGET, 0.0)]), PointPrompt(120.0, 230.0))
    other = _feat()
    d = _dets(0.1, 1, [_target(1)], [_feat()], target_feature=other.astype(np.float32), mask_box=_target(1))
    tr.update(None, d)
    expect = 0.5 * F_TARGET + 0.5 * other
    np.testing.assert_allclose(tr.memory.vector, expect / np.linalg.norm(expect), atol=1e-5)


def test_predict_at_imu_rate_is_gyro_compensated():
    from companion.frames import PinholeCamera
    cam = PinholeCamera(600, 600, 320, 240, 640, 480)
    tr = Tracker(TrackerConfig(), cam)
    tr.start(None, _dets(0.0, 0, [[300, 220, 40, 40]]), BoxPrompt(np.array([300.0, 220.0, 40.0, 40.0])))
    for i in range(1, 21):
        est = tr.predict(0.01 * i, np.array([0.0, 0.0, 0.5]))  # yaw right: the scene moves left
    assert est.box_xywh_px[0] < 300.0 - 50.0
    assert est.state == TrackState.TRACKING


def test_click_inside_a_tiny_far_target_starts_on_it():
    """A click inside an 8x8 px target in a 1280x720 frame starts on that target (the click start's
    native local search), not on the proposal whose centre is nearest the click."""
    import cv2

    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur(np.clip(rng.normal(110, 12, (720, 1280, 3)), 0, 255).astype(np.uint8), (5, 5), 0)
    target = np.array([803.0, 411.0, 8.0, 8.0])
    img[411:419, 803:811] = (30, 40, 190)
    # the frame's proposals (found at a reduced scale): the target is not among them; the nearest
    # centre is a box of ground just beside it, and a large region holds it off-centre
    boxes = [[812, 400, 30, 30], [600, 300, 400, 300], [100, 100, 50, 50]]
    tr = Tracker(TrackerConfig(), None)
    est = tr.start(img, _dets(0.0, 0, boxes, size=(1280, 720)), PointPrompt(807.0, 415.0))
    assert est.state == TrackState.TRACKING
    b = est.box_xywh_px
    assert b[0] <= 807.0 <= b[0] + b[2] and b[1] <= 415.0 <= b[1] + b[3]
    ix = max(0.0, min(b[0] + b[2], 811) - max(b[0], 803)) * max(0.0, min(b[1] + b[3], 419) - max(b[1], 411))
    assert ix / (b[2] * b[3] + 64 - ix) >= 0.5, b


def _textured(rng, h, w, blur=7):
    import cv2

    return cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3)).astype(np.uint8), (blur, blur), 0)


def test_learned_layer_follows_the_target_and_coasts_when_it_is_gone():
    """The learned-online layer (a correlation filter on the backbone's features) carries the
    target with no proposal at all, and its confidence says when the target has left: the state is
    TRACKING while it is there and not once it is gone (no box reported on the background)."""
    rng = np.random.default_rng(4)
    bg = _textured(rng, 360, 480, 15)
    patch = _textured(rng, 48, 40, 3)
    cfg = TrackerConfig(lambda_dcf=3.0)
    tr = Tracker(cfg, None, refiner=None)
    assert tr.learned is not None

    def frame(k, visible=True):
        img = bg.copy()
        if visible:
            x = 150 + 4 * k
            img[150:198, x:x + 40] = patch
        return img

    none = lambda k: _dets(k / 10, k, np.zeros((0, 4)), size=(480, 360))  # noqa: E731
    est = tr.start(frame(0), none(0), BoxPrompt(np.array([150.0, 150.0, 40.0, 48.0])))
    assert est.state == TrackState.TRACKING
    for k in range(1, 15):
        est = tr.update(frame(k), none(k))
        assert est.state == TrackState.TRACKING, k
        assert abs(est.box_xywh_px[0] - (150 + 4 * k)) < 8 and abs(est.box_xywh_px[1] - 150) < 8, (k, est.box_xywh_px)
    states = [tr.update(frame(k, visible=False), none(k)).state for k in range(15, 25)]
    assert TrackState.TRACKING not in states[2:], states


def test_layers_learn_nothing_from_a_box_the_learned_layer_does_not_confirm():
    """The target leaves; a proposal on the background is still chosen (the estimate follows it:
    COASTING), but the correlation filter and the template layer are not trained on it: the filter
    keeps the target's model (its learn count stays) and the template is not re-learnt there."""
    rng = np.random.default_rng(5)
    bg = np.full((360, 480, 3), 90, np.uint8)  # featureless: once the target is gone the filter sees nothing
    patch = _textured(rng, 48, 40, 3)
    cfg = TrackerConfig(lambda_dcf=3.0, lambda_template=3.0, template_backend="ncc", accept_score_min=0.0,
                        reacquire_score_min=0.0)
    tr = Tracker(cfg, None)

    def frame(k, visible=True):
        img = bg.copy()
        if visible:
            img[150:198, 150 + 4 * k:190 + 4 * k] = patch
        return img

    dets = lambda k, box: _dets(k / 10, k, [box], size=(480, 360))  # noqa: E731
    tr.start(frame(0), dets(0, [150, 150, 40, 48]), BoxPrompt(np.array([150.0, 150.0, 40.0, 48.0])))
    for k in range(1, 8):
        assert tr.update(frame(k), dets(k, [150 + 4 * k, 150, 40, 48])).state == TrackState.TRACKING
    learnt = tr.learned.filter.frames
    tmpl = tr.refiner._tmpl.copy()
    states = []
    for k in range(8, 16):  # gone; the only proposal drifts over the background
        states.append(tr.update(frame(k, visible=False), dets(k, [182 + 2 * (k - 8), 150, 40, 48])).state)
    assert TrackState.TRACKING not in states[2:], states
    np.testing.assert_allclose(tr.predict(1.6, None).box_xywh_px[0], 196, atol=4)  # the estimate followed it
    assert tr.learned.filter.frames <= learnt + 2  # at most the frames still confirmed as it left
    assert np.abs(tr.refiner._tmpl - tmpl).mean() < 0.5 * np.abs(tmpl - tmpl.mean()).mean()


def test_the_estimate_carries_the_detectors_hints():
    """The detector's hints travel in the estimate: the mask box (the chosen box while TRACKING,
    the prediction else) and a whole-frame search while COASTING or LOST (the prediction may be
    wrong), never while TRACKING or IDLE."""
    cfg = TrackerConfig(coast_timeout_s=0.5)
    tr = Tracker(cfg, None)
    idle = tr.predict(0.0, None)
    assert not idle.full_search and idle.mask_box_xywh_px is None
    assert not tr.start(None, _dets(0.0, 0, [_target(0)]), BoxPrompt(_target(0))).full_search
    assert not tr.update(None, _dets(0.1, 1, [_target(1)])).full_search
    est = tr.update(None, _dets(0.15, 2, [_target(2)]))
    np.testing.assert_array_equal(est.mask_box_xywh_px, _target(2))  # tracking: the chosen box
    est = tr.update(None, Detections.empty(0.2, 3, (640, 480)))
    assert est.state == TrackState.COASTING and est.full_search
    np.testing.assert_array_equal(est.mask_box_xywh_px, tr.mask_box())  # coasting: the prediction
    est = tr.predict(1.0, None)
    assert est.state == TrackState.LOST and est.full_search


class _ScriptedFilter:
    """The learned-online layer's interface: its peak where the test says (the box the prior's size,
    as the real layer's), at the test's peak-to-sidelobe ratio."""

    ready = True

    def __init__(self):
        self.at, self.psr = None, 50.0

    def reset(self):
        pass

    def start(self, image, box):
        self.at = np.asarray(box, float)[:2] + np.asarray(box, float)[2:] / 2

    def learn(self, box):
        pass

    def locate(self, image, prior):
        from companion.tracking.learned import DcfResult

        p = np.asarray(prior, float)
        box = np.array([self.at[0] - p[2] / 2, self.at[1] - p[3] / 2, p[2], p[3]])
        return DcfResult(box=box, peak=1.0, psr=self.psr, response=np.zeros((2, 2)), centre_xy=(0.0, 0.0), cell_px=8.0)


def test_a_weak_filter_peak_moves_the_box_little_a_sharp_one_halfway():
    """The learned layer's pull on the box it confirms grows with its confidence, 1 - psr_min / psr:
    just above the PSR where it goes blind its peak barely moves the chosen proposal (it learns
    from that box: a weak peak pulling halfway drifts with its own pull), a sharp peak pulls it
    halfway (weight ~1)."""
    from companion.tracking.choice import dcf_confidence

    assert dcf_confidence(5.0, 10.0) == 0.0 and dcf_confidence(np.nan, 10.0) == 0.0
    assert dcf_confidence(20.0, 10.0) == 0.5 and dcf_confidence(7.0, 0.0) == 1.0
    img = np.zeros((480, 640, 3), np.uint8)
    shifts = {}
    for psr in (11.0, 1000.0):
        dcf = _ScriptedFilter()
        tr = Tracker(TrackerConfig(lambda_dcf=3.0, dcf_psr_min=10.0), None, refiner=None, learned=dcf)
        tr.start(img, _dets(0.0, 0, [[200, 200, 40, 60]]), BoxPrompt(np.array([200.0, 200.0, 40.0, 60.0])))
        dcf.psr, dcf.at = psr, np.array([232.0, 230.0])  # 12 px right of the proposal's centre
        est = tr.update(img, _dets(0.1, 1, [[200, 200, 40, 60]]))
        assert est.state == TrackState.TRACKING
        shifts[psr] = est.measured_box_xywh_px[0] - 200.0
    assert 0 < shifts[11.0] < 1.2 and abs(shifts[1000.0] - 6.0) < 0.1, shifts
