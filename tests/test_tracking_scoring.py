"""IOU, cosine and the combined score pick the right box among distractors."""

import numpy as np

from companion.tracking.memory import AppearanceMemory
from companion.tracking.scoring import (combined_scores, cosine_to_many, gather_parts, iou_one_to_many, iou_pairwise,
                                       valid_boxes)


def test_iou_hand_made():
    a = np.array([0.0, 0.0, 10.0, 10.0])
    b = np.array([[0, 0, 10, 10], [5, 0, 10, 10], [20, 20, 5, 5], [0, 0, 5, 5], [np.nan, 0, 1, 1], [0, 0, 0, 10]], float)
    np.testing.assert_allclose(iou_one_to_many(a, b), [1.0, 50 / 150, 0.0, 0.25, 0.0, 0.0])
    np.testing.assert_allclose(iou_pairwise(b[:4], np.repeat(a[None], 4, 0)), [1.0, 50 / 150, 0.0, 0.25])
    assert iou_one_to_many(None, b).shape == (6,)
    assert iou_one_to_many(a, np.zeros((0, 4))).shape == (0,)
    np.testing.assert_array_equal(valid_boxes(b), [True, True, True, True, False, False])


def test_cosine_missing_gives_none():
    assert cosine_to_many(None, np.ones((3, 4))) is None
    assert cosine_to_many(np.ones(4), None) is None
    assert cosine_to_many(np.ones(4), np.ones((3, 5))) is None
    np.testing.assert_allclose(cosine_to_many(np.array([1.0, 0]), np.array([[1.0, 0], [0, 2.0], [-3.0, 0]])), [1, 0, -1])


def test_motion_terms_pick_the_overlapping_box():
    last = np.array([100.0, 100.0, 40.0, 40.0])
    pred = np.array([110.0, 100.0, 40.0, 40.0])
    boxes = np.array([[300, 100, 40, 40], [112, 102, 40, 40], [60, 100, 40, 40], [np.nan, 1, 1, 1]], float)
    s, terms = combined_scores(boxes, last, pred, None, None, 3, 3, 4)
    assert int(np.argmax(s)) == 1
    assert s[3] == -np.inf
    assert np.all(terms["map"] == 0)


def test_appearance_beats_a_closer_distractor():
    rng = np.random.default_rng(0)
    f_target = rng.normal(size=64)
    f_target /= np.linalg.norm(f_target)
    last = np.array([100.0, 100.0, 40.0, 40.0])
    # A distractor overlaps the last box more than the target (which moved half a box away).
    boxes = np.array([[115, 100, 40, 40], [80, 100, 40, 40]], float)
    other = rng.normal(size=64)
    other -= (other @ f_target) * f_target  # orthogonal appearance
    feats = np.stack([other, f_target + 0.05 * rng.normal(size=64)])
    feats /= np.linalg.norm(feats, axis=1, keepdims=True)
    s_motion, _ = combined_scores(boxes, last, last, f_target, feats, 3, 3, 0)
    s_all, _ = combined_scores(boxes, last, last, f_target, feats, 3, 3, 4)
    assert int(np.argmax(s_motion)) == 0
    assert int(np.argmax(s_all)) == 1




def test_memory_complementary_filter():
    m = AppearanceMemory(0.9)
    m.update(np.array([1.0, 0.0]))
    m.update(np.array([0.0, 1.0]))
    np.testing.assert_allclose(m.vector, np.array([0.9, 0.1]) / np.hypot(0.9, 0.1))
    assert not m.update(np.array([np.nan, 1.0]))
    assert not m.update(None)
    assert not m.update(np.zeros(2))


def test_gather_parts_completes_a_part_of_the_template_box_and_nothing_else():
    """The simulator's walker as the proposals see it: head + shirt above the stripe (202-262) and
    trousers below (267-359), the template on the whole (203-358).  The chosen trousers grow to the
    whole; a neighbour beside the template, a region straddling it and a box already whole stay out."""
    tmpl = np.array([467.0, 203.0, 27.0, 155.0])
    trousers = np.array([467.0, 267.0, 27.0, 92.0])
    upper = [467.0, 202.0, 27.0, 60.0]
    band = [467.0, 226.0, 27.0, 36.0]  # inside the upper part
    neighbour = [520.0, 200.0, 30.0, 160.0]
    straddling = [427.0, 155.0, 67.0, 107.0]
    boxes = np.array([neighbour, band, straddling, trousers, upper, [np.nan, 0, 1, 1]], float)
    whole = gather_parts(trousers, boxes, tmpl)
    np.testing.assert_allclose(whole, [467.0, 202.0, 27.0, 157.0])
    assert iou_one_to_many(tmpl, whole[None])[0] > 0.98
    # nothing completes a box that is already the template's, nor one with no part of it around
    np.testing.assert_allclose(gather_parts(tmpl, boxes, tmpl), tmpl)
    np.testing.assert_allclose(gather_parts(trousers, np.array([neighbour, straddling]), tmpl), trousers)
    np.testing.assert_allclose(gather_parts(trousers, np.zeros((0, 4)), tmpl), trousers)
