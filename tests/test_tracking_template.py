"""The pixel template layer: locates a moving textured target, fuses with proposals, carries misses."""

import numpy as np
import pytest

from companion.config import TrackerConfig
from companion.messages import Detections, TrackState
from companion.tracking import Tracker
from companion.tracking.template import NccTemplate, build_template_layer

RNG = np.random.default_rng(3)
TEX = np.repeat(np.repeat(RNG.integers(0, 255, (6, 4, 3), dtype=np.uint8), 5, 0), 5, 1)  # 5-px blocks


def _image(x, y):
    img = np.full((240, 320, 3), 90, np.uint8)
    img[y:y + 30, x:x + 20] = TEX
    return img


def _cfg(**kw):
    base = dict(lambda_template=3.0, template_backend="ncc", template_carry=True, template_blend=0.5)
    base.update(kw)
    return TrackerConfig(**base)


def test_layer_off_by_default_and_backend_fallback():
    assert build_template_layer(TrackerConfig()) is None
    assert build_template_layer(_cfg(template_backend="off")) is None
    assert isinstance(build_template_layer(_cfg()), NccTemplate)


def test_ncc_locates_the_target():
    layer = build_template_layer(_cfg())
    layer.start(_image(100, 100), np.array([100.0, 100.0, 20.0, 30.0]))
    box, conf = layer.locate(_image(108, 96), np.array([100.0, 100.0, 20.0, 30.0]))
    assert conf > 0.9
    assert abs(box[0] - 108) <= 2 and abs(box[1] - 96) <= 2


def test_fuse_rules():
    layer = build_template_layer(_cfg(template_blend=0.5, template_fuse_min_iou=0.3, template_min_conf=0.5))
    prop = np.array([0.0, 0.0, 20.0, 20.0])
    tmpl = np.array([4.0, 0.0, 20.0, 20.0])
    np.testing.assert_allclose(layer.fuse(prop, tmpl, 0.9, True), [2.0, 0.0, 20.0, 20.0])
    np.testing.assert_allclose(layer.fuse(prop, tmpl, 0.1, True), prop)  # unsure template: proposal
    np.testing.assert_allclose(layer.fuse(prop, tmpl + [100, 0, 0, 0], 0.9, True), prop)  # disagree
    np.testing.assert_allclose(layer.fuse(None, tmpl, 0.9, True), tmpl)  # carry a missed detection
    assert layer.fuse(None, tmpl, 0.9, False) is None  # never re-acquires on the template alone
    assert layer.fuse(None, None, 0.0, True) is None


@pytest.mark.parametrize("carry", [True, False])
def test_tracker_carries_missing_detections_with_the_template(carry):
    tr = Tracker(_cfg(template_carry=carry), None, refiner=build_template_layer(_cfg(template_carry=carry)))
    d0 = Detections(0.0, 0, (320, 240), np.array([[100, 100, 20, 30]], np.float32), np.ones(1, np.float32))
    tr.select_point(d0, 110, 115, image_bgr=_image(100, 100))
    for k in range(1, 6):
        est = tr.update(Detections.empty(0.1 * k, k, (320, 240)), image_bgr=_image(100 + 3 * k, 100))
    if carry:
        assert est.state == TrackState.TRACKING
        assert abs(est.measured_box_xywh_px[0] - 115) <= 2
    else:
        assert est.state == TrackState.COASTING
