"""Embedded default backend, feature sampling, masked re-feed, oracle, build_perception errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from companion.config import load_profile
from companion.messages import Detections, Frame
from companion.perception import PerceptionError, build_perception
from companion.perception.base import FeatureMaps, features_at, masked_copy
from companion.perception.effnet_lite import (EfficientNetLite0, fold_batchnorm, load_efficientnet_lite0,
                                              wheel_weights_path)
from companion.perception.proposals import ProposalGenerator, gate, iou_xywh
from companion.protocols import Perception

torch.set_num_threads(1)


def scene(w=320, h=192, box=(120, 60, 60, 50), seed=0):
    rng = np.random.default_rng(seed)
    img = (rng.integers(97, 103, (h, w, 3))).astype(np.uint8)
    x, y, bw, bh = box
    img[y:y + bh, x:x + bw] = (20, 30, 60)
    img[y + 10:y + 20, x + 10:x + bw - 10] = (240, 240, 240)
    return img


@pytest.fixture(scope="module")
def profile():
    return load_profile("indoor").with_overrides({"perception.feature_input_width_px": 160,
                                                  "perception.feature_input_height_px": 96})


@pytest.fixture(scope="module")
def perception(profile):
    return build_perception(profile)


def test_effnet_weights_strict_load_and_counts():
    sd = torch.load(wheel_weights_path(), map_location="cpu", weights_only=True)
    assert len(sd) == 296
    net = load_efficientnet_lite0()
    assert sum(p.numel() for p in net.parameters()) == 4_652_008  # 4.65 M incl. the classifier
    x = torch.randn(1, 3, 96, 160)
    with torch.inference_mode():
        maps = net.feature_maps(x)
        assert [tuple(m.shape) for m in maps] == [(1, 24, 24, 40), (1, 40, 12, 20), (1, 112, 6, 10), (1, 320, 3, 5)]
        ref = net(x)
        folded = fold_batchnorm(load_efficientnet_lite0())
        assert torch.allclose(folded(x), ref, atol=1e-3)


def test_effnet_wrong_file_is_clear_error(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(PerceptionError, match="not a readable"):
        load_efficientnet_lite0(str(bad))
    small = tmp_path / "small.pth"
    sd = EfficientNetLite0(num_classes=10).state_dict()
    torch.save(sd, small)
    with pytest.raises(PerceptionError, match="does not fit"):
        load_efficientnet_lite0(str(small))


def test_features_at_is_bilinear_and_normalised():
    # a map whose channel 0 is the x coordinate of the cell centre in input pixels
    s = 4
    xs = (torch.arange(10, dtype=torch.float32) + 0.5) * s
    m = torch.stack([xs.view(1, 10).expand(6, 10), torch.ones(6, 10)])
    fm = FeatureMaps(maps=[m], scale_xy=(1.0, 1.0), strides=(s,))
    # unnormalised value check through the ratio of the two channels
    f = features_at(fm, np.array([[10.0, 8.0], [13.0, 8.0]]))
    assert np.allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-6)
    assert np.allclose(f[:, 0] / f[:, 1], [10.0, 13.0], atol=1e-4)
    assert features_at(fm, np.zeros((0, 2))).shape == (0, 2)


def test_proposals_find_the_object_and_gate():
    img = scene()
    gen = ProposalGenerator(long_side_px=320)
    boxes, scores = gen.propose(img)
    assert boxes.dtype == np.float32 and boxes.shape[1] == 4 and scores.shape == (len(boxes),)
    assert np.all((scores >= 0) & (scores <= 1))
    truth = np.array([[120, 60, 60, 50]], np.float32)
    assert iou_xywh(truth, boxes).max() >= 0.8
    gb, _ = gen.propose(img, truth[0] + np.array([4, -3, 2, 2], np.float32))
    assert len(gb) <= len(boxes) + 50 and iou_xywh(truth, gb).max() >= 0.8
    assert np.all(gate(gb, truth[0]))


def test_embedded_process_contract(perception, profile):
    assert isinstance(perception, Perception)
    img = scene()
    d = perception.process(Frame(t_s=1.5, seq=7, image_bgr=img))
    assert isinstance(d, Detections) and d.frame_seq == 7 and d.image_size_wh_px == (320, 192)
    assert d.target_feature is None and len(d) > 0 and len(d) <= profile.perception.max_detections
    assert d.features.shape == (len(d), 24 + 40 + 112 + 320) and d.features.dtype == np.float32
    assert np.allclose(np.linalg.norm(d.features, axis=1), 1.0, atol=1e-5)
    b = d.boxes_xywh_px
    assert np.all(b[:, 0] >= 0) and np.all(b[:, 0] + b[:, 2] <= 320 + 1e-3) and np.all(b[:, 1] + b[:, 3] <= 192 + 1e-3)
    assert iou_xywh(np.array([[120, 60, 60, 50]]), b).max() >= 0.8
    assert d.latency_s > 0


def test_masked_refeed_feature_comes_from_the_masked_copy(perception):
    img = scene()
    box = np.array([120, 60, 60, 50], np.float32)
    d = perception.process(Frame(t_s=0.0, seq=0, image_bgr=img), box)
    assert d.target_feature.shape == (496,) and abs(np.linalg.norm(d.target_feature) - 1) < 1e-5
    assert np.allclose(d.mask_box_xywh_px, box)
    # the same feature as running the masked copy alone at the box centre
    det = perception.detector
    fm = det.maps_for([masked_copy(img, box, det.mask_fill_bgr)])[0]
    ref = features_at(fm, np.array([[150.0, 85.0]]))[0]
    assert float(ref @ d.target_feature) > 0.9999
    # and it differs from the live frame's feature there (the context is masked out)
    live = features_at(det.maps_for([img])[0], np.array([[150.0, 85.0]]))[0]
    assert float(live @ d.target_feature) < 0.9999
    # the masked copy changes with the outside, the live frame's features do not see the mask
    other = img.copy()
    other[:, :100] = 0
    d2 = perception.process(Frame(t_s=0.0, seq=1, image_bgr=other), box)
    assert float(d2.target_feature @ d.target_feature) > 0.99  # outside is masked out either way


def test_mask_box_outside_frame_gives_no_target_feature(perception):
    d = perception.process(Frame(t_s=0.0, seq=0, image_bgr=scene()), np.array([1000, 1000, 10, 10.0]))
    assert d.target_feature is None and d.mask_box_xywh_px is None


def test_bad_frame_is_a_perception_error(perception):
    with pytest.raises(PerceptionError):
        perception.process(Frame(t_s=0.0, seq=0, image_bgr=np.zeros((10, 10), np.uint8)))


def test_oracle():
    prof = load_profile("indoor").with_overrides({"perception.backend": "oracle", "perception.oracle_noise_px": 1.0})
    o = build_perception(prof)
    img = np.zeros((100, 200, 3), np.uint8)
    d = o.process(Frame(t_s=0.0, seq=0, image_bgr=img, truth_box_xywh_px=(50, 20, 30, 40)))
    assert len(d) == 1 and d.features is None and abs(d.boxes_xywh_px[0, 0] - 50) < 6
    assert len(o.process(Frame(t_s=0.0, seq=1, image_bgr=img, truth_box_xywh_px=None))) == 0
    assert len(o.process(Frame(t_s=0.0, seq=2, image_bgr=img, truth_box_xywh_px=(300, 20, 30, 40)))) == 0
    a = build_perception(prof).process(Frame(t_s=0.0, seq=0, image_bgr=img, truth_box_xywh_px=(50, 20, 30, 40)))
    assert np.array_equal(a.boxes_xywh_px, d.boxes_xywh_px)  # seeded


def test_missing_weights_is_a_startup_error(tmp_path):
    for backend in ("fastsam", "onnx"):
        prof = load_profile("indoor").with_overrides({"perception.backend": backend})
        with pytest.raises(PerceptionError, match="weights_path"):
            build_perception(prof)
        prof = prof.with_overrides({"perception.weights_path": str(tmp_path / "nope.bin")})
        with pytest.raises(PerceptionError, match="does not exist"):
            build_perception(prof)


def test_relative_weights_path_resolves_against_profile(tmp_path):
    prof = load_profile("indoor").with_overrides({"perception.weights_path": "w/lite0.pth"})
    prof = prof.model_copy(update={"source_path": str(tmp_path / "p.toml")})
    (tmp_path / "w").mkdir()
    (tmp_path / "w" / "lite0.pth").write_bytes(Path(wheel_weights_path()).read_bytes())
    from companion.perception import resolve_weights_path

    assert resolve_weights_path(prof) == tmp_path / "w" / "lite0.pth"


def test_cap_keeps_the_gated_proposals_first(profile):
    perc = build_perception(profile.with_overrides({"perception.max_detections": 4}))
    img = scene()
    for k in range(6):  # clutter far from the target
        img[10 + 25 * k:20 + 25 * k, 5:25] = (200, 20 * k, 0)
    box = np.array([120, 60, 60, 50], np.float32)
    d = perc.process(Frame(t_s=0.0, seq=0, image_bgr=img), box)
    assert 0 < len(d) <= 4
    c = d.boxes_xywh_px[:, :2] + d.boxes_xywh_px[:, 2:] / 2
    assert np.all(np.abs(c[:, 0] - 150) <= 3 * 60) and np.all(np.abs(c[:, 1] - 85) <= 3 * 50)
    assert iou_xywh(box[None], d.boxes_xywh_px).max() >= 0.8


def test_degenerate_frames_give_defined_results(perception):
    for shape in [(1, 1, 3), (7, 300, 3), (600, 20, 3)]:
        img = np.random.default_rng(0).integers(0, 255, shape).astype(np.uint8)
        d = perception.process(Frame(t_s=0.0, seq=0, image_bgr=img), np.array([-5, -5, 10, 10.0]))
        assert d.boxes_xywh_px.shape[1] == 4 and d.features.shape == (len(d), 496)
        assert d.target_feature is not None
        assert perception.process(Frame(t_s=0.0, seq=1, image_bgr=img), np.array([np.nan, 0, 1, 1.0])).target_feature is None


# --- the tracking path: masked re-feed as a crop, gate-region proposals between full searches -------
def big_scene():
    """960x544 frame with a small target far from the borders (its masked crop is not the whole input)."""
    img = scene(w=960, h=544, box=(450, 250, 40, 60), seed=3)
    img[50:120, 80:200] = (200, 40, 40)  # unrelated context that the masked copy must not see
    return img


def test_masked_crop_matches_the_whole_masked_frame():
    from companion.perception.base import DetectorPerception
    from companion.perception.embedded import EmbeddedDetector

    img, box = big_scene(), np.array([450, 250, 40, 60], np.float32)
    frame = Frame(t_s=0.0, seq=0, image_bgr=img)
    whole = DetectorPerception(EmbeddedDetector((320, 192), masked_crop=False))
    crop = DetectorPerception(EmbeddedDetector((320, 192), masked_crop=True, masked_crop_margin_px=64))
    det = crop.detector
    c, (x0, y0) = det.masked_crop_of(det._small(img), box, (960, 544))
    assert c.shape[0] <= 192 and c.shape[1] < 320 and x0 % 32 == 0 and y0 % 32 == 0
    assert np.all(c[0, 0] == det.mask_fill_bgr)
    a, b = whole.process(frame, box), crop.process(frame, box)
    assert float(a.target_feature @ b.target_feature) > 0.95  # measured 0.976 on a real frame
    assert abs(np.linalg.norm(b.target_feature) - 1) < 1e-5
    # the live frame's boxes and features do not depend on how the masked copy is fed
    assert np.allclose(a.boxes_xywh_px, b.boxes_xywh_px) and np.allclose(a.features, b.features, atol=1e-5)
    # the masked crop does not see the context
    other = img.copy()
    other[50:120, 80:200] = (0, 200, 0)
    assert float(crop.process(Frame(t_s=0.0, seq=1, image_bgr=other), box).target_feature @ b.target_feature) > 0.9999
    whole.detector.close()
    det.close()


def test_replicate_padding_off_is_the_plain_network():
    net = fold_batchnorm(load_efficientnet_lite0())
    x = torch.randn(1, 3, 64, 96)
    with torch.inference_mode():
        for m0, m1 in zip(net.feature_maps(x), net.feature_maps(x, (False, False, False, False))):
            assert torch.allclose(m0, m1)
        # a flat input: replicate padding continues it, so every cell of every map is the same
        flat = torch.full((1, 3, 64, 96), 0.25)
        for m in net.feature_maps(flat, (True, True, True, True)):
            assert torch.allclose(m, m[..., :1, :1].expand_as(m), atol=1e-5)


def test_full_search_every_and_request():
    from companion.perception.embedded import EmbeddedDetector

    det = EmbeddedDetector((64, 64), full_search_every=3, parallel=False)
    assert [det._take_full(True) for _ in range(7)] == [True, False, False, True, False, False, True]
    assert [det._take_full(True) for _ in range(2)] == [False, False]
    assert det._take_full(False) and det._take_full(False)  # no prior (no target): always the whole frame
    assert det._take_full(True) is True  # ... and a new target's first frame with a prior is a full search
    assert det._take_full(True) is False
    assert det._take_full(True, requested=True) is True and det._take_full(True) is False  # the tracker's hint
    assert all(EmbeddedDetector((64, 64), full_search_every=1, parallel=False)._take_full(True) for _ in range(3))


def test_gate_region_proposals_keep_the_target():
    img, box = big_scene(), np.array([450, 250, 40, 60], np.float32)
    gen = ProposalGenerator(480)
    prior = box + np.array([3, -2, 0, 0], np.float32)
    bf, _, pf = gen.propose_prioritised(img, prior, full=True)
    br, sr, pr = gen.propose_prioritised(img, prior, full=False)
    assert pr.any() and len(br) == len(sr) == len(pr)
    context = np.array([[80, 50, 120, 70]], np.float32)  # far from the prior: only the full search sees it
    assert iou_xywh(context, bf).max() >= 0.8 and (len(br) == 0 or iou_xywh(context, br).max() < 0.1)
    assert iou_xywh(box[None], br[pr]).max() >= 0.8 and iou_xywh(box[None], bf[pf]).max() >= 0.8
    assert np.all(gate(br[pr], prior))
    # region boxes stay near the prior (+-5 prior sizes)
    c = br[:, :2] + br[:, 2:] / 2
    assert np.all(np.abs(c[:, 0] - 470) <= 5 * 40 + 1) and np.all(np.abs(c[:, 1] - 280) <= 5 * 60 + 1)


def test_the_full_search_hint_widens_the_proposals_of_that_frame():
    """``process(frame, mask, full_search=True)`` (the tracker's re-detection hint) makes that
    frame's proposals search the whole frame between the detector's own full searches; the next
    frame is back on the gate region."""
    from companion.perception.base import DetectorPerception
    from companion.perception.embedded import EmbeddedDetector

    img, box = big_scene(), np.array([450, 250, 40, 60], np.float32)
    frame = Frame(t_s=0.0, seq=0, image_bgr=img)
    p = DetectorPerception(EmbeddedDetector((320, 192), full_search_every=100))
    full = []
    for hint in (False, False, True, False):
        p.process(frame, box, full_search=hint)
        full.append(p.last_stages["full_search"])
    p.detector.close()
    assert full == [1.0, 0.0, 1.0, 0.0]


def test_live_region_keeps_boxes_and_close_features():
    from companion.perception.base import DetectorPerception
    from companion.perception.embedded import EmbeddedDetector

    img, box = big_scene(), np.array([450, 250, 40, 60], np.float32)
    frame = Frame(t_s=0.0, seq=0, image_bgr=img)
    a = DetectorPerception(EmbeddedDetector((320, 192), full_search_every=2))
    b = DetectorPerception(EmbeddedDetector((320, 192), full_search_every=2, live_region=True))
    region, (x0, y0) = b.detector.live_region_of(b.detector._small(img), box, (960, 544))
    assert region.shape[1] < 320 and x0 % 32 == 0 and y0 % 32 == 0
    for _ in range(2):  # a full-search frame, then a gate-region one (the live pass on the region)
        da, db = a.process(frame, box), b.process(frame, box)
        assert np.allclose(da.boxes_xywh_px, db.boxes_xywh_px) and len(db) > 0
        assert float(np.min(np.sum(da.features * db.features, axis=1))) > 0.9
        assert float(da.target_feature @ db.target_feature) > 0.9999
    a.detector.close()
    b.detector.close()


def test_onnxruntime_backbone_matches_torch():
    """The ONNX Runtime graph (the default on the CPU) computes the torch reference's maps: plain
    (odd sizes: TF "same" padding) and with every replicate pattern of the masked crop."""
    from companion.perception.effnet_ort import OrtBackbone
    from companion.perception.embedded import EmbeddedDetector

    ref = EmbeddedDetector((320, 192), parallel=False, backbone_runtime="torch")
    ort = OrtBackbone(ref.net, threads=1)
    rng = np.random.default_rng(0)
    cases = [((2, 192, 320), None), ((1, 272, 480), None), ((1, 33, 47), None)]
    cases += [((1, 128, 96), tuple(bool(m >> i & 1) for i in range(4))) for m in range(16)]
    cases += [((1, 75, 133), (True, False, True, False))]
    for shape, rep in cases:
        batch = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
        for a, b in zip(ref._forward(batch, rep), ort.feature_maps(batch, rep)):
            assert tuple(a.shape) == b.shape
            assert float(np.abs(a.numpy() - b).max()) <= 1e-5 * float(np.abs(a.numpy()).max()) + 1e-5, (shape, rep)
    ref.close()


def test_onnxruntime_detector_matches_torch_detector():
    """End to end on the tracking path: same boxes, features within float tolerance."""
    from companion.perception.base import DetectorPerception
    from companion.perception.embedded import EmbeddedDetector

    img, box = big_scene(), np.array([450, 250, 40, 60], np.float32)
    frame = Frame(t_s=0.0, seq=0, image_bgr=img)
    kw = dict(full_search_every=2, live_region=True)
    a = DetectorPerception(EmbeddedDetector((320, 192), backbone_runtime="torch", **kw))
    b = DetectorPerception(EmbeddedDetector((320, 192), backbone_runtime="onnxruntime", **kw))
    assert a.detector.backbone_runtime == "torch" and b.detector.backbone_runtime == "onnxruntime"
    for mask in (None, box, box):  # no mask; a full-search frame; a gate-region frame (live region pass)
        da, db = a.process(frame, mask), b.process(frame, mask)
        assert np.array_equal(da.boxes_xywh_px, db.boxes_xywh_px) and np.array_equal(da.scores, db.scores)
        assert np.abs(da.features - db.features).max() < 1e-5
        if mask is not None:
            assert np.abs(da.target_feature - db.target_feature).max() < 1e-5
    a.detector.close()
    b.detector.close()


def test_proposal_helpers_equal_opencv_and_numpy():
    """The fast paths inside the proposals give exactly what the plain calls give: one Sobel pair
    for the three Canny maps, all bounding rects at once, unique rows through int64 keys."""
    import cv2

    from companion.perception.proposals import CANNY_THRESHOLDS, _bounding_rects, _unique_rows

    img = big_scene()
    gray = cv2.cvtColor(cv2.resize(img, (480, 272), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    dx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    dy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    for lo, hi in CANNY_THRESHOLDS:
        e = cv2.Canny(gray, lo, hi)
        assert np.array_equal(cv2.Canny(dx, dy, lo, hi), e)
        cs, _ = cv2.findContours(e, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        assert np.array_equal(_bounding_rects(cs), np.array([cv2.boundingRect(c) for c in cs], np.int32))
    rng = np.random.default_rng(0)
    b = rng.integers(0, 40, (500, 4)).astype(np.int32)  # many duplicates
    assert np.array_equal(_unique_rows(b), np.unique(b, axis=0))
    assert _unique_rows(np.zeros((0, 4), np.int32)).shape == (0, 4)
