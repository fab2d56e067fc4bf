"""The pixel template layer: locates a moving textured target, fuses with proposals, carries misses."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from companion.config import TrackerConfig
from companion.messages import BoxPrompt, Detections, PointPrompt, TrackState
from companion.tracking import Tracker
from companion.tracking.scoring import iou_one_to_many
from companion.tracking.template import NanoTemplate, NccTemplate, TemplateError, build_template_layer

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


def _csrt_boxes(cfg, frames):
    layer = build_template_layer(cfg)
    layer.start(frames[0], np.array([60.0, 40.0, 120.0, 150.0]))
    out = []
    for f in frames[1:]:
        layer.locate(f, None)
        out.append(layer._own.copy())  # CSRT's own box (the layer's is scaled by its pixel match)
    return out


@pytest.mark.parametrize("field,value", [("csrt_admm_iterations", 1), ("csrt_admm_iterations", 2),
                                         ("csrt_use_segmentation", False)])
def test_csrt_parameters_act(field, value):
    """The tracker.csrt_* fields are OpenCV's TrackerCSRT_Params: the schema's defaults track as a
    plain TrackerCSRT_create(); each field set otherwise changes the boxes."""
    if not hasattr(cv2, "TrackerCSRT_Params"):
        pytest.skip("no CSRT in this OpenCV")
    tex = np.repeat(np.repeat(np.random.default_rng(5).integers(0, 255, (15, 12, 3), dtype=np.uint8), 10, 0), 10, 1)
    frames = []
    for k in range(8):  # 8 frames: segmentation's effect shows from the 7th
        img = np.full((300, 400, 3), 90, np.uint8)
        img[40 + 3 * k:190 + 3 * k, 60 + 4 * k:180 + 4 * k] = tex[:150, :120]
        frames.append(img)
    cfg = _cfg(template_backend="csrt")
    if not hasattr(build_template_layer(cfg), "_factory"):
        pytest.skip("no CSRT in this OpenCV")
    plain = cv2.TrackerCSRT_create()
    plain.init(frames[0], (60, 40, 120, 150))
    want = [np.asarray(plain.update(f)[1], float) for f in frames[1:]]
    np.testing.assert_array_equal(_csrt_boxes(cfg, frames), want)
    other = _csrt_boxes(_cfg(template_backend="csrt", **{field: value}), frames)
    assert any(not np.array_equal(a, b) for a, b in zip(other, want))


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
    tr.start(_image(100, 100), d0, PointPrompt(110, 115))
    for k in range(1, 6):
        est = tr.update(_image(100 + 3 * k, 100), Detections.empty(0.1 * k, k, (320, 240)))
    if carry:
        assert est.state == TrackState.TRACKING
        assert abs(est.measured_box_xywh_px[0] - 115) <= 2
    else:
        assert est.state == TrackState.COASTING


def _dets(t, seq, rows):
    b = np.asarray(rows, np.float32).reshape(-1, 4)
    return Detections(t, seq, (320, 240), b, np.ones(len(b), np.float32))


@pytest.mark.parametrize("lead", [False, True])
def test_template_lead_rejects_a_disagreeing_distractor(lead):
    # The target moves right; its own proposal disappears and a distractor proposal appears beside
    # it, overlapping the last box a little (IOU term > accept_score_min).  Template-led: the
    # distractor is not chosen, the template carries; without it the tracker jumps.
    cfg = _cfg(template_lead=lead, accept_score_min=0.3, lambda_ekf=0.0)
    tr = Tracker(cfg, None, refiner=build_template_layer(cfg))
    tr.start(_image(100, 100), _dets(0.0, 0, [[100, 100, 20, 30]]), PointPrompt(110, 115))
    est = tr.update(_image(103, 100), _dets(0.1, 1, [[88, 104, 20, 30]]))
    if lead:
        assert est.state == TrackState.TRACKING and abs(est.measured_box_xywh_px[0] - 103) <= 2
    else:
        assert abs(est.measured_box_xywh_px[0] - 88) <= 1


def test_template_lead_lets_a_disagreeing_proposal_re_acquire_on_the_next_frame():
    # The same distractor, with the re-acquisition bar below its score: template-led, it is refused
    # on the first frame without an agreeing proposal (the template carries the box) and is a
    # re-acquisition on the next one.
    cfg = _cfg(template_lead=True, accept_score_min=0.3, reacquire_score_min=0.3, lambda_ekf=0.0)
    tr = Tracker(cfg, None, refiner=build_template_layer(cfg))
    tr.start(_image(100, 100), _dets(0.0, 0, [[100, 100, 20, 30]]), PointPrompt(110, 115))
    est = tr.update(_image(103, 100), _dets(0.1, 1, [[88, 104, 20, 30]]))
    assert est.state == TrackState.TRACKING and abs(est.measured_box_xywh_px[0] - 103) <= 2
    est = tr.update(_image(106, 100), _dets(0.2, 2, [[88, 104, 20, 30]]))
    assert abs(est.measured_box_xywh_px[0] - 88) <= 1


def test_lambda_ekf_no_gyro_applies_only_until_a_gyro_sample():
    cfg = TrackerConfig(lambda_ekf=3.0, lambda_ekf_no_gyro=0.0)
    tr = Tracker(cfg, None, refiner=None)
    tr.start(None, _dets(0.0, 0, [[100, 100, 20, 30]]), PointPrompt(110, 115))
    tr.update(None, _dets(0.1, 1, [[102, 100, 20, 30]]))
    assert tr.last_terms["ekf"] >= 0 and tr._gyro_seen is False
    s0 = tr._score
    tr.predict(0.15, np.zeros(3))
    tr.update(None, _dets(0.2, 2, [[104, 100, 20, 30]]))
    assert tr._gyro_seen and tr._score > s0  # the EKF term now counts


# ---------------------------------------------------------------- nanotrack (bring-your-own weights)
NANO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "models" / "nanotrack-v2"
needs_nano = pytest.mark.skipif(not NANO.is_dir(), reason="../shared/data/models/nanotrack-v2 not beside the checkout")


def _nano_cfg(d, **kw):
    return _cfg(template_backend="nanotrack", template_weights_dir=str(d), **kw)


def test_nanotrack_config_needs_a_folder():
    with pytest.raises(ValidationError, match="template_weights_dir"):
        TrackerConfig(template_backend="nanotrack")
    with pytest.raises(ValidationError):
        TrackerConfig(template_backend="siamrpn")
    assert TrackerConfig(template_backend="nanotrack", template_weights_dir="/x").template_weights_dir == "/x"


def test_nanotrack_bad_folders_are_start_up_errors(tmp_path):
    with pytest.raises(TemplateError, match="does not exist"):
        build_template_layer(_nano_cfg(tmp_path / "missing"))
    with pytest.raises(TemplateError, match="no backbone"):
        build_template_layer(_nano_cfg(tmp_path))
    (tmp_path / "nanotrack_backbone.onnx").write_bytes(b"\x08\x07not an onnx model at all")
    (tmp_path / "nanotrack_head.onnx").write_bytes(b"\x00" * 64)
    with pytest.raises(TemplateError, match="do not load"):
        build_template_layer(_nano_cfg(tmp_path))
    (tmp_path / "second_backbone.onnx").write_bytes(b"")
    with pytest.raises(TemplateError, match="exactly one"):
        build_template_layer(_nano_cfg(tmp_path))


@needs_nano
def test_nanotrack_swapped_pair_is_refused(tmp_path):
    # the real files, read in place through links whose names swap their roles
    (tmp_path / "x_backbone.onnx").symlink_to(NANO / "nanotrack_head_sim_v2.onnx")
    (tmp_path / "x_head.onnx").symlink_to(NANO / "nanotrack_backbone_sim_v2.onnx")
    with pytest.raises(TemplateError, match="do not load / run"):
        build_template_layer(_nano_cfg(tmp_path))


@needs_nano
def test_nanotrack_layer_tracks_and_drives_the_tracker():
    layer = build_template_layer(_nano_cfg(NANO))
    assert isinstance(layer, NanoTemplate)
    big = lambda x, y: cv2.resize(_image(x, y), (640, 480), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    layer.start(big(100, 100), np.array([200.0, 200.0, 40.0, 60.0]))
    box, conf = layer.locate(big(106, 98), np.array([200.0, 200.0, 40.0, 60.0]))
    assert 0.5 < conf <= 1.0
    assert abs(box[0] - 212) <= 4 and abs(box[1] - 196) <= 4
    # behind the same interface the tracker carries missed detections with it (template_carry)
    cfg = _nano_cfg(NANO)
    tr = Tracker(cfg, None, refiner=build_template_layer(cfg))
    d0 = Detections(0.0, 0, (640, 480), np.array([[200, 200, 40, 60]], np.float32), np.ones(1, np.float32))
    tr.start(big(100, 100), d0, PointPrompt(220, 230))
    for k in range(1, 5):
        est = tr.update(big(100 + 3 * k, 100), Detections.empty(0.1 * k, k, (640, 480)))
    assert est.state == TrackState.TRACKING
    assert abs(est.measured_box_xywh_px[0] - (200 + 24)) <= 5


def test_nanotrack_fuse_keeps_its_centre_and_aspect_and_takes_a_low_passed_scale_from_agreeing_proposals():
    cfg = _nano_cfg("/x", template_blend=0.3, template_min_conf=0.9, template_scale_alpha=0.8)
    layer = NanoTemplate(cfg, factory=None)  # fuse() is pure: no tracker is built
    tmpl, prop = np.array([100.0, 100.0, 40.0, 40.0]), np.array([96.0, 90.0, 60.0, 50.0])
    r = np.mean(np.log(prop[2:] / tmpl[2:]))  # the proposal's scale relative to the template
    box = layer.fuse(prop, tmpl, 0.95, True)
    np.testing.assert_allclose(box[:2] + box[2:] / 2, [120.0, 120.0])  # the template's centre
    np.testing.assert_allclose(box[2:], tmpl[2:] * np.exp(0.3 * r))  # its aspect, 0.3 of the scale in log space
    # a proposal of the template's own size moves the low-passed scale by (1 - alpha) only
    np.testing.assert_allclose(layer.fuse(tmpl, tmpl, 0.95, True)[2:], tmpl[2:] * np.exp(0.3 * 0.8 * r))
    # a box that is not a proposal (the filter's, at the prior's size) is no measurement of the scale
    np.testing.assert_allclose(layer.fuse(tmpl * [1, 1, 1.2, 1.2], tmpl, 0.95, True, measured=False)[2:],
                               tmpl[2:] * np.exp(0.3 * 0.8 * r))
    np.testing.assert_allclose(layer.fuse(None, tmpl, 0.95, True)[2:], tmpl[2:] * np.exp(0.3 * 0.8 * r))  # carried
    np.testing.assert_allclose(layer.fuse(prop, tmpl, 0.5, True), prop)  # unsure (lost) template: the proposal
    np.testing.assert_allclose(layer.fuse(prop, tmpl + [200, 0, 0, 0], 0.95, True), prop)  # disagree
    flat = NanoTemplate(_nano_cfg("/x", template_blend=0.0, template_min_conf=0.9), factory=None)
    np.testing.assert_allclose(flat.fuse(prop, tmpl, 0.95, True), tmpl)  # blend 0: the template's box as it is


class _ScriptedDcf:
    """The learned-online layer's interface, seeing the target where the test says (psr 50)."""

    ready = True

    def __init__(self):
        self.at = None

    def reset(self):
        pass

    def start(self, image, box):
        self.at = np.asarray(box, float)

    def learn(self, box):
        pass

    def locate(self, image, prior):
        from companion.tracking.learned import DcfResult

        return DcfResult(box=self.at.copy(), peak=1.0, psr=50.0, response=np.zeros((2, 2)), centre_xy=(0.0, 0.0),
                         cell_px=8.0)


@needs_nano
def test_a_confident_nanotrack_leads_the_correlation_filter_and_the_state_says_when_they_disagree():
    # The target moves right with no proposals; the correlation filter claims it stayed behind.  The
    # confident learned template keeps the box (COASTING while the two disagree, no jump to the
    # filter's peak, NanoTrack not re-initialised there) and TRACKING resumes when they agree again.
    big = lambda x, y: cv2.resize(_image(x, y), (640, 480), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    cfg = _nano_cfg(NANO, template_blend=0.3, template_min_conf=0.9, template_lead=True, lambda_dcf=3.0)
    dcf = _ScriptedDcf()
    tr = Tracker(cfg, None, refiner=build_template_layer(cfg), learned=dcf)
    tr.start(big(100, 100), Detections.empty(0.0, 0, (640, 480)), BoxPrompt(np.array([200.0, 200.0, 40.0, 60.0])))
    for k in range(1, 6):
        est = tr.update(big(100 + 5 * k, 100), Detections.empty(0.1 * k, k, (640, 480)))
        if k >= 3:  # 30 px and more from the filter's peak (IOU < 0.3): they disagree
            assert est.state == TrackState.COASTING
            # the estimate follows the template (the EKF lags it a few px), not the filter's peak at x = 200
            assert abs(est.box_xywh_px[0] - (200 + 10 * k)) <= 10 and est.box_xywh_px[0] >= 220
    dcf.at = np.array([260.0, 200.0, 40.0, 60.0])  # the filter finds the target again
    est = tr.update(big(130, 100), Detections.empty(0.6, 6, (640, 480)))
    assert est.state == TrackState.TRACKING and abs(est.measured_box_xywh_px[0] - 260) <= 5


@needs_nano
def test_the_shipped_nanotrack_profile_builds_the_learned_layer_from_the_users_folder():
    from companion.config import load_profile

    prof = load_profile("nanotrack").with_overrides({"tracker.template_weights_dir": str(NANO)})
    assert prof.tracker.template_backend == "nanotrack" and prof.tracker.template_lead
    layer = build_template_layer(prof.tracker)
    assert isinstance(layer, NanoTemplate) and layer.learned


def _growing(k, growth):
    """A 40x50 textured target on a flat background growing by ``growth`` per frame, drifting 1 px
    a frame (nearest-neighbour texture: CSRT's own scale search does not follow it)."""
    tex = np.random.default_rng(5).integers(0, 255, (12, 10, 3), dtype=np.uint8)
    s = growth ** k
    w, h = int(round(40 * s)), int(round(50 * s))
    img = np.full((360, 480, 3), 90, np.uint8)
    x, y = 200 - w // 2 + k, 170 - h // 2
    img[y:y + h, x:x + w] = cv2.resize(tex, (w, h), interpolation=cv2.INTER_NEAREST)
    return img, np.array([x, y, w, h], float)


@pytest.mark.parametrize("growth", [0.995, 1.0])
def test_csrt_box_scale_follows_the_pixels_not_the_proposals(growth):
    """The CSRT layer's box is CSRT's scaled by a multi-scale match of its pixels: on a target
    shrinking 0.5 %/frame (x0.55 in 120 frames) it follows where CSRT alone does not; agreeing
    proposals 25 % too large on every frame (a loose box; their sizes once fed the scale and ran it
    away) do not move it, nor does a constant size."""
    layer = _csrt_scale_layer()
    img, truth = _growing(0, growth)
    layer.start(img, truth)
    for k in range(1, 121):
        img, truth = _growing(k, growth)
        box, conf = layer.locate(img, None)
        c = truth[:2] + truth[2:] / 2
        prop = np.r_[c - 1.25 * truth[2:] / 2, 1.25 * truth[2:]]
        layer.learn(img, layer.fuse(prop, box, conf, True))
        size = np.sqrt(box[2] * box[3] / (truth[2] * truth[3]))
        assert 0.85 <= size <= 1.15, (k, size)
        assert iou_one_to_many(box, truth[None])[0] >= 0.5, k  # on the target
    # the scaling did the work (CSRT's own box kept its size): g ~ the log growth, ln 0.55 = -0.6
    assert abs(layer._change - 120 * np.log(growth)) < 0.15


def test_csrt_pixel_scale_never_grows_csrts_box():
    """On a growing target the layer's box is never larger than CSRT's own (g <= 0): a box too large
    is the one the proposals' completion (scoring.gather_parts) follows."""
    layer = _csrt_scale_layer()
    img, truth = _growing(0, 1.005)
    layer.start(img, truth)
    for k in range(1, 61):
        img, truth = _growing(k, 1.005)
        box, conf = layer.locate(img, None)
        layer.learn(img, layer.fuse(box, box, conf, True))
        assert layer._change <= 0.0 and box[2] <= layer._own[2] + 1e-9 and box[3] <= layer._own[3] + 1e-9, k


def _csrt_scale_layer():
    cfg = _cfg(template_backend="csrt", template_blend=0.7, template_lead=True, csrt_admm_iterations=2,
               csrt_use_segmentation=False)  # indoor's CSRT settings
    layer = build_template_layer(cfg)
    if not hasattr(layer, "_factory"):
        pytest.skip("no CSRT in this OpenCV")
    return layer


@pytest.mark.parametrize("box", [(300.0, 20.0, 3.0, 144.0), (20.0, 100.0, 420.0, 10.0)])
def test_csrt_layer_refuses_a_sliver_box_and_keeps_tracking(box):
    """OpenCV's CSRT segfaults on its first update after an init on a box of ~40:1 (the process
    dies: in flight, the app).  The layer neither starts nor restarts on such a box: a start leaves
    it not ready, a restart keeps the tracker it had."""
    layer = _csrt_scale_layer()
    img, truth = _growing(0, 1.0)
    layer.start(img, np.array(box))
    assert not layer.ready
    layer.start(img, truth)
    assert layer.ready
    assert not layer.learn(img, np.array(box))  # not restarted there
    b, _ = layer.locate(_growing(1, 1.0)[0], None)  # the process is alive and the layer on the target
    assert iou_one_to_many(b, truth[None])[0] >= 0.5


def test_csrt_layer_refusing_a_box_at_the_corner_is_no_start_not_an_exception():
    """OpenCV's CSRT raises (its padding is empty) on a 2 x 3 px box at the frame's corner, a box
    the size checks pass: the layer does not start, and a restart there keeps the tracker it had."""
    layer = _csrt_scale_layer()
    img = np.random.default_rng(0).integers(0, 255, (544, 960, 3), dtype=np.uint8)
    corner = np.array([958.1, 541.0, 12.5, 13.1])
    layer.start(img, corner)
    assert not layer.ready
    layer.start(img, np.array([400.0, 200.0, 40.0, 60.0]))
    assert layer.ready and not layer.learn(img, corner)
    box, _ = layer.locate(img, None)
    assert iou_one_to_many(box, np.array([[400.0, 200.0, 40.0, 60.0]]))[0] >= 0.5


@needs_nano
def test_nanotrack_layer_refusing_a_sliver_restart_keeps_its_tracker_and_its_scale():
    """As CSRT's: a restart on a box no target has is refused (learn says so), and the layer keeps
    the tracker it had with the proposals' scale ratio it had measured."""
    layer = build_template_layer(_nano_cfg(NANO))
    big = lambda x, y: cv2.resize(_image(x, y), (640, 480), interpolation=cv2.INTER_NEAREST)  # noqa: E731
    layer.start(big(100, 100), np.array([200.0, 200.0, 40.0, 60.0]))
    box, conf = layer.locate(big(100, 100), None)
    layer.fuse(np.array([195.0, 195.0, 50.0, 70.0]), box, conf, True)  # an agreeing, larger proposal
    ratio = layer._log_scale
    assert ratio is not None
    assert layer.learn(big(100, 100), np.array([400.0, 20.0, 3.0, 144.0])) is False
    assert layer._log_scale == ratio
    assert layer.learn(big(100, 100), np.array([400.0, 300.0, 40.0, 60.0])) is True  # a real box: restarted
    assert layer._log_scale is None
