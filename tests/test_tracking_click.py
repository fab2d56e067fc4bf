"""The click start (companion/tracking/click.py): a click always starts on the object under it,
tiny far targets included; bad clicks give defined results."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.messages import Detections
from companion.perception.proposals import iou_xywh
from companion.tracking.click import click_start

SOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sot"
needs_sot = pytest.mark.skipif(not (SOT / "truck2").is_dir(), reason="../shared/data/sot not beside the checkout")


def _dets(boxes, size=(1280, 720)):
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    return Detections(t_s=0.0, frame_seq=0, image_size_wh_px=size, boxes_xywh_px=b, scores=np.ones(len(b), np.float32))


def _iou(a, b) -> float:
    return float(iou_xywh(np.asarray(a, float)[None], np.asarray(b, float)[None])[0, 0])


def _contains(b, x, y) -> bool:
    return b[0] <= x <= b[0] + b[2] and b[1] <= y <= b[1] + b[3]


def _real_frames():
    """A drone frame (truck2's town, 1280x720) as the background and a real object (car16_1's red
    car, first annotated box) as the texture."""
    bg = cv2.imread(str(sorted((SOT / "truck2" / "img").iterdir())[60]))
    car_img = cv2.imread(str(sorted((SOT / "car16_1" / "img").iterdir())[0]))
    x, y, w, h = (np.loadtxt(SOT / "car16_1" / "groundtruth_rect.txt", delimiter=",", max_rows=1) - [1, 1, 0, 0]).astype(int)
    return bg, car_img[y + h // 5:y + h - h // 5, x + w // 5:x + w - w // 5]  # its own pixels, not the road


@needs_sot
@pytest.mark.parametrize("w,h", [(8, 8), (11, 8), (21, 12)])
def test_tiny_far_target_gets_its_own_box(w, h):
    """The issue's far targets (11x8, 21x12 px in 1280x720) and a car at 100 m (8x8): the frame's
    proposals (found at 480 px) miss them; the native local search finds them."""
    bg, car = _real_frames()
    rng = np.random.default_rng(w * 100 + h)
    for _ in range(3):
        img = bg.copy()
        x, y = int(rng.integers(100, 1100)), int(rng.integers(100, 600))
        img[y:y + h, x:x + w] = cv2.resize(car, (w, h), interpolation=cv2.INTER_AREA)
        cx, cy = x + w / 2, y + h / 2
        # the frame's detections: a quadrant and a block of the ground that contain the click off-centre
        st = click_start(img, _dets([[0, 0, 640, 360], [x - 60, y - 20, 90, 70]]), cx, cy)
        assert st.box_xywh_px is not None and _contains(st.box_xywh_px, cx, cy)
        assert _iou(st.box_xywh_px, [x, y, w, h]) >= 0.5, (st, (x, y, w, h))


def _scene():
    """Grey textured ground, a 40x60 target with a darker 20x20 'shirt', a look-alike beside it."""
    rng = np.random.default_rng(3)
    img = np.clip(rng.normal(120, 6, (480, 640, 3)), 0, 255).astype(np.uint8)
    img[200:260, 100:140] = (40, 60, 200)
    img[215:235, 110:130] = (20, 30, 120)
    img[200:260, 150:190] = (40, 60, 200)
    return img


def test_prefers_the_object_under_the_click_to_the_nearest_centre():
    img = _scene()
    target = [100, 200, 40, 60]
    # detections: the whole frame, the pair of look-alikes, a box beside the click whose centre is
    # nearer the click than the target's own
    dets = _dets([[0, 0, 640, 480], [100, 200, 90, 60], target, [122, 228, 16, 8]], size=(640, 480))
    st = click_start(img, dets, 118.0, 232.0)
    assert st.box_xywh_px is not None and _contains(st.box_xywh_px, 118.0, 232.0)
    assert _iou(st.box_xywh_px, target) >= 0.7, st
    # the same without any detection: the local search alone finds it
    st = click_start(img, _dets([], size=(640, 480)), 120.0, 230.0)
    assert _iou(st.box_xywh_px, target) >= 0.5 and st.reason == "local", st


def test_flat_image_falls_back_to_a_box_around_the_click():
    img = np.full((240, 320, 3), 90, np.uint8)
    st = click_start(img, None, 50.0, 60.0)
    assert st.reason == "fallback" and _contains(st.box_xywh_px, 50.0, 60.0)
    assert np.all(np.isfinite(st.box_xywh_px)) and st.box_xywh_px[2] > 0 and st.box_xywh_px[3] > 0


def test_bad_clicks_and_no_image():
    img = _scene()
    d = _dets([[100, 200, 40, 60], [300, 300, 20, 20]], size=(640, 480))
    for x, y in ((640.0, 10.0), (-1.0, 10.0), (float("nan"), 10.0), (10.0, float("inf"))):
        assert click_start(img, d, x, y) == click_start(None, d, x, y)
        assert click_start(img, d, x, y).box_xywh_px is None and click_start(img, d, x, y).reason == "outside"
    assert click_start(None, None, 1.0, 1.0).reason == "nothing"
    assert click_start(None, _dets([], size=(640, 480)), 1.0, 1.0).reason == "nothing"
    # no image: a detection that contains the click, else (the only case) the nearest centre
    st = click_start(None, d, 110.0, 210.0)
    assert st.reason == "detection" and st.detection_index == 0
    st = click_start(None, d, 290.0, 290.0)
    assert st.reason == "nearest" and st.detection_index == 1
    nan = _dets([[np.nan, 0, 10, 10], [0, 0, -1, 5]], size=(640, 480))
    assert click_start(None, nan, 5.0, 5.0).reason == "nothing"
    assert click_start(img, nan, 120.0, 230.0).box_xywh_px is not None  # NaN detections ignored, pixels used


@pytest.mark.parametrize("w,h", [(20, 60), (30, 114)])
def test_a_click_on_one_part_starts_on_the_whole_figure(w, h):
    """A walker as the simulator draws him (a shirt over 47 % of the height, trousers under it):
    the shirt has the ground's brightness but not its colour (its outline is weak), the trousers
    are dark.  The click at the figure's centre lies on the trousers, whose box alone (half the
    figure, IoU ~0.52) has the most support; the part merge adds the shirt that tiles it."""
    rng = np.random.default_rng(w)
    img = np.clip(rng.normal(120, 6, (480, 640, 3)), 0, 255).astype(np.uint8)
    for _ in range(2):
        x, y = int(rng.integers(100, 500)), int(rng.integers(60, 300))
        scene = img.copy()
        split = int(0.47 * h)
        scene[y:y + split, x:x + w] = (80, 140, 100)  # shirt: grey level ~121, as the ground's 120
        scene[y + split:y + h, x:x + w] = (40, 40, 50)  # trousers
        st = click_start(scene, None, x + w / 2, y + h / 2)
        assert st.box_xywh_px is not None and _contains(st.box_xywh_px, x + w / 2, y + h / 2)
        b = st.box_xywh_px
        covered = max(0.0, min(b[0] + b[2], x + w) - max(b[0], x)) * max(0.0, min(b[1] + b[3], y + h) - max(b[1], y))
        # the whole figure (the trousers' box covers 53 % of it), and not much of the ground
        assert covered >= 0.9 * w * h and b[2] * b[3] <= 2 * w * h, (st, (x, y, w, h))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_click_on_a_figure_of_stacked_parts_starts_on_the_whole_figure(seed):
    """The simulator's walker: hair, face, shirt, a stripe across it, shirt, trousers -- five or six
    stacked bands of different colours on a textured lawn, clicked at the figure's centre (on the
    shirt band under the stripe).  No proposal is the figure and each single union of the clicked
    band with a neighbour is less of an object than the band; the whole is found by the non-greedy
    growth (a greedy merge stopped on the band: lockstep flights at seed 2 started on a 37x28 box of
    a 34x130 walker)."""
    rng = np.random.default_rng(seed)
    img = np.clip(rng.normal((60, 120, 70), 10, (544, 960, 3)), 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (5, 5), 0)
    x, y, w, h = 463, 203, 34, 130
    shirt = np.array([30, 40, 200]) + rng.integers(-20, 20, 3)
    trousers = rng.integers(20, 120, 3)
    bands = [(0.0, 0.06, (20, 20, 30)), (0.06, 0.18, (110, 140, 190)), (0.18, 0.35, shirt), (0.35, 0.38, 255 - shirt),
             (0.38, 0.56, shirt), (0.56, 1.0, trousers)]
    for a, b, c in bands:
        x0 = x + (w // 4 if b <= 0.18 else 0)  # the head is narrower than the body
        x1 = x + w - (w // 4 if b <= 0.18 else 0)
        img[y + int(a * h):y + int(b * h), x0:x1] = np.clip(np.asarray(c) * rng.uniform(0.9, 1.1), 0, 255)
    cx, cy = x + w / 2, y + h / 2
    st = click_start(img, None, cx, cy)
    assert st.box_xywh_px is not None and _contains(st.box_xywh_px, cx, cy)
    assert _iou(st.box_xywh_px, [x, y, w, h]) >= 0.7, (st, (x, y, w, h))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_figure_whose_parts_out_contrast_it_starts_on_the_whole_figure(seed):
    """The simulator's runner at seed 5: a red shirt cut by a thin cyan stripe, dark-teal trousers,
    the head against a dark tree line above the horizon, clicked at his centre (on the shirt band
    under the stripe).  The band's own ring (25 % of its 16 px height: the stripe and the trousers'
    top) has none of its colour, while the whole runner's ring of trees shared a 12-colour palette
    bin with his trousers, and every union on the way to him was off the click's centre: the start
    was the 37x16 band (lockstep flights at seed 5 tracked a third of the time in all five outdoor
    scenarios)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((544, 960, 3))
    img[:166] = (235, 200, 150)  # sky
    img[166:206] = (40, 85, 55)  # trees up to the horizon
    img[206:212] = (180, 190, 165)  # haze on the horizon
    img[212:] = (58, 120, 70)  # lawn
    img[166:] += rng.normal(0, 8, (544 - 166, 960, 3))
    img = cv2.GaussianBlur(np.clip(img, 0, 255).astype(np.uint8), (5, 5), 0)
    x, y, w, h = 463, 203, 34, 130
    shirt = np.clip((np.array([23, 30, 156]) + rng.integers(-10, 10, 3)) * rng.uniform(0.95, 1.05), 0, 255)
    bands = [(0.0, 0.05, (34, 42, 55)), (0.05, 0.18, (94, 118, 156)), (0.18, 0.41, shirt), (0.41, 0.44, (155, 149, 62)),
             (0.44, 0.56, shirt), (0.56, 1.0, (67, 77, 17))]
    for a, b, c in bands:
        inset = w // 4 if b <= 0.18 else 0  # the head is narrower than the body
        img[y + int(a * h):y + int(b * h), x + inset:x + w - inset] = c
    cx, cy = x + w / 2, y + h / 2
    st = click_start(img, None, cx, cy)
    assert st.box_xywh_px is not None and _contains(st.box_xywh_px, cx, cy)
    assert _iou(st.box_xywh_px, [x, y, w, h]) >= 0.7, (st, (x, y, w, h))
