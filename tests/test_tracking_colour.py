"""The colour identity layer (issue 13, honest state): its histogram and coefficient, and the
tracker reporting a look-alike of other colours as COASTING (an unconfirmed box), not TRACKING."""

import numpy as np

from companion.config import TrackerConfig
from companion.messages import BoxPrompt, Detections, TrackState
from companion.tracking import Tracker
from companion.tracking.colour import ColourIdentity, colour_hist, similarity

BG = (60, 140, 60)  # green field
RED, BLUE = (30, 30, 200), (200, 60, 20)  # BGR


def _img(box=None, colour=RED, size=(360, 480)):
    img = np.zeros((*size, 3), np.uint8)
    img[:] = BG
    if box is not None:
        x, y, w, h = (int(v) for v in box)
        img[y:y + h, x:x + w] = colour
        img[y + h // 3:y + h // 2, x:x + w] = (20, 20, 20)  # a dark band: two colours in the target
    return img


def _dets(k, boxes):
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    return Detections(t_s=k / 10, frame_seq=k, image_size_wh_px=(480, 360), boxes_xywh_px=b,
                      scores=np.ones(len(b), np.float32))


def test_histogram_and_coefficient():
    box = np.array([100.0, 100.0, 40.0, 60.0])
    a = colour_hist(_img(box), box)
    assert a is not None and abs(a.sum() - 1) < 1e-6
    assert similarity(a, colour_hist(_img(box + [30, 10, 0, 0]), box + [30, 10, 0, 0])) > 0.99  # moved: same
    assert similarity(a, colour_hist(_img(box, BLUE), box)) < 0.6  # other colours
    big = np.array([10.0, 10.0, 400.0, 300.0])  # sampled on a grid: the same answer for a large box
    assert similarity(colour_hist(_img(big), big), a) > 0.95
    for bad in (None, [np.nan, 0, 10, 10], [0, 0, 0, 10], [1000, 1000, 20, 20]):
        assert colour_hist(_img(box), bad) is None
    assert colour_hist(None, box) is None


def test_level_is_relative_to_the_tracked_frames():
    box = np.array([100.0, 100.0, 40.0, 60.0])
    c = ColourIdentity(0.6)
    assert c.check(_img(box), box) == (True, None)  # no model yet: no evidence
    c.start(_img(box), box)
    ok, k = c.check(_img(box), box)
    assert ok and k > 0.99
    c.learn(k)
    assert not c.check(_img(box, BLUE), box)[0]
    assert c.check(_img(box + [5, 0, 0, 0]), box)[0]


def _run(swap_colour, cfg):
    tr = Tracker(cfg, None, refiner=None, learned=None)
    box = lambda k: np.array([100.0 + 4 * k, 150.0, 40.0, 60.0])  # noqa: E731
    tr.start(_img(box(0)), _dets(0, [box(0)]), BoxPrompt(box(0)))
    states = []
    for k in range(1, 16):  # from frame 8 another object (swap_colour) stands where the target was
        colour = RED if k < 8 else swap_colour
        states.append(tr.update(_img(box(k), colour), _dets(k, [box(k)])).state)
    return states


def test_a_look_alike_of_other_colours_is_coasting_not_tracking():
    """Every geometric layer agrees on the swapped object (same box, same motion): only its colours
    tell.  With the colour layer it is reported COASTING; the same colours stay TRACKING; without
    the layer the swap is TRACKING throughout."""
    on = TrackerConfig(colour_ratio_min=0.6)
    states = _run(BLUE, on)
    assert all(s == TrackState.TRACKING for s in states[:7]), states
    assert TrackState.TRACKING not in states[7:], states
    assert all(s == TrackState.TRACKING for s in _run(RED, on)), "the target itself must stay TRACKING"
    assert all(s == TrackState.TRACKING for s in _run(BLUE, TrackerConfig())), "0 = off"


def test_no_image_no_colour_veto():
    tr = Tracker(TrackerConfig(colour_ratio_min=0.9), None, refiner=None, learned=None)
    b = np.array([100.0, 150.0, 40.0, 60.0])
    tr.start(None, _dets(0, [b]), BoxPrompt(b))
    assert tr.colour is not None and tr.colour.model is None
    assert tr.update(None, _dets(1, [b + [4, 0, 0, 0]])).state == TrackState.TRACKING


def test_the_estimate_does_not_follow_a_box_of_other_colours():
    """The target (red, moving right) goes behind an occluder; the only proposal is the occluder
    (blue, a growing box drifting left: the ratchet a lambda_iou chain follows).  The estimate
    coasts on the target's motion instead of following it, and the target is TRACKING again where
    it reappears."""
    tr = Tracker(TrackerConfig(colour_ratio_min=0.6, reacquire_score_min=0.5), None, refiner=None, learned=None)
    target = lambda k: np.array([100.0 + 4 * k, 150.0, 40.0, 60.0])  # noqa: E731
    tr.start(_img(target(0)), _dets(0, [target(0)]), BoxPrompt(target(0)))
    for k in range(1, 8):
        assert tr.update(_img(target(k)), _dets(k, [target(k)])).state == TrackState.TRACKING
    for k in range(8, 14):  # the occluder: proposals overlapping the last box, growing and moving left
        occ = np.array([100.0 + 4 * 7 - 6 * (k - 7), 145.0, 40.0 + 6 * (k - 7), 70.0])
        est = tr.update(_img(occ, BLUE), _dets(k, [occ]))
        assert est.state != TrackState.TRACKING
    # the estimate went on to the right with the target, not left with the occluder
    assert est.box_xywh_px[0] > target(7)[0], est.box_xywh_px
    est = tr.update(_img(target(14)), _dets(14, [target(14)]))
    assert est.state == TrackState.TRACKING
    assert abs(est.box_xywh_px[0] - target(14)[0]) < 8.0


def test_reference_discounts_the_background_a_loose_start_box_carries():
    """A start box half target (a thin red pole), half field: the plain histogram of that box
    matches the field as well as the target (it cannot tell them apart); the discriminative
    reference (colours weighted by object vs surround) matches the target and rejects a box of the
    field's colour, and the target's box agrees again after a box of field was vetoed."""
    from companion.tracking.colour import object_model

    img = np.zeros((360, 480, 3), np.uint8)
    img[:] = BG
    img[100:160, 200:220] = RED  # the target: 20 x 60 px
    start = np.array([200.0, 100.0, 40.0, 60.0])  # the right half is field
    tight, field = np.array([200.0, 100.0, 20.0, 60.0]), np.array([300.0, 200.0, 20.0, 60.0])
    plain = colour_hist(img, start)
    assert abs(similarity(plain, colour_hist(img, tight)) - similarity(plain, colour_hist(img, field))) < 0.1
    model = object_model(img, start)
    assert model is not None and abs(model.sum() - 1) < 1e-6
    assert similarity(model, colour_hist(img, tight)) > 0.9
    assert similarity(model, colour_hist(img, field)) < 0.5
    c = ColourIdentity(0.7)
    c.start(img, start)
    ok, k = c.check(img, tight)
    assert ok
    c.learn(k)
    assert not c.check(img, field)[0]
    assert c.check(img, start)[0], "the start box itself (half target) still agrees"
    for bad in (None, [np.nan, 0, 10, 10], [0, 0, 0, 10], [1000, 1000, 20, 20]):
        assert object_model(img, bad) is None


def test_a_barely_passing_look_alike_does_not_walk_the_level_down():
    """The level is the mean over all tracked frames: 50 frames of the target at 0.9, then 30 of a
    look-alike passing barely at 0.65 (>= 0.7 x level) leave it at their mean (0.81), so a worse
    one at 0.5 is vetoed -- a running mean of rate 0.05 would have fallen to 0.70 and passed it."""
    img = np.zeros((360, 480, 3), np.uint8)
    img[:] = BG
    img[100:160, 200:220] = RED
    c = ColourIdentity(0.7)
    c.start(img, np.array([200.0, 100.0, 20.0, 60.0]))
    for k in [0.9] * 50 + [0.65] * 30:
        assert k >= c.ratio_min * c.level if c.level is not None else True
        c.learn(k)
    assert abs(c.level - (50 * 0.9 + 30 * 0.65) / 80) < 1e-9
    assert 0.5 < c.ratio_min * c.level
    c.learn(float("nan"))  # no coefficient: nothing learnt
    assert c.n_learnt == 80
