"""Evaluation metrics on hand-made cases, and the dataset layouts."""

import numpy as np

from companion.eval.datasets import find_sequences, load_groundtruth
from companion.eval.metrics import THRESHOLDS, mean_metrics, sequence_metrics, success_curve, tracked_share


def test_perfect_and_failed_frames():
    gt = np.array([[10, 10, 20, 20]] * 4, float)
    pred = gt.copy()
    m = sequence_metrics(pred, gt)
    assert m["success_auc"] == 20 / 21  # IoU 1 is not > 1
    assert m["precision_20px"] == 1.0 and m["mean_iou"] == 1.0 and m["overlap"] == 1.0 and m["tracked"] == 1.0
    pred[2] = [10, 10, 0, 0]  # a failure: empty box at the last corner (centre 10 px off)
    m = sequence_metrics(pred, gt, failed=[False, False, True, False])
    assert np.isclose(m["mean_iou"], 0.75)
    assert m["overlap"] == 0.75
    assert m["precision_20px"] == 1.0  # the corner is 14.1 px from the centre


def test_success_curve_uses_strict_threshold():
    c = success_curve(np.array([0.0, 0.5, 1.0]))
    assert len(c) == len(THRESHOLDS) == 21
    assert c[0] == 2 / 3  # IoU > 0
    assert c[10] == 1 / 3  # IoU > 0.5: only the 1.0
    assert c[-1] == 0.0


def test_half_overlap_and_precision_boundary():
    gt = np.array([[0, 0, 10, 10], [0, 0, 10, 10]], float)
    pred = np.array([[5, 0, 10, 10], [20, 0, 10, 10]], float)  # IoU 1/3, then 0 with centre 20 px off
    m = sequence_metrics(pred, gt)
    assert np.isclose(m["mean_iou"], 1 / 6)
    assert m["precision_20px"] == 1.0  # 20 px counts as within 20 px
    assert m["overlap"] == 0.5


def test_nan_annotation_rows_are_left_out():
    gt = np.array([[0, 0, 10, 10], [np.nan] * 4], float)
    pred = np.array([[0, 0, 10, 10], [50, 50, 10, 10]], float)
    m = sequence_metrics(pred, gt)
    assert m["mean_iou"] == 1.0


def test_false_tracking_and_lost_recall():
    """Reported-as-tracked frames off the target are false tracking; frames where the target is
    not there (IoU < 0.1, or NaN: out of view) should be reported as coasting / lost."""
    gt = np.array([[0, 0, 10, 10]] * 4 + [[np.nan] * 4] * 2, float)
    pred = np.array([[0, 0, 10, 10], [50, 50, 10, 10], [50, 50, 10, 10], [0, 0, 10, 10],
                     [50, 50, 10, 10], [50, 50, 10, 10]], float)
    reported = np.array([True, True, False, True, True, False])
    m = sequence_metrics(pred, gt, reported=reported)
    assert m["false_tracking"] == 1 / 4  # of the 4 scored frames, frame 1 is tracked and off the target
    assert m["off_target_frames"] == 4  # frames 1, 2 (IoU 0) and 4, 5 (NaN)
    assert m["lost_recall"] == 2 / 4  # frames 2 and 5 are reported as not tracking
    assert m["mean_iou"] == 0.5  # the NaN rows stay out of the box metrics
    # a peer: reported = it returned a box (not failed)
    p = sequence_metrics(pred, gt, failed=~reported)
    assert p["false_tracking"] == m["false_tracking"] and p["lost_recall"] == m["lost_recall"]
    # nothing off the target: lost_recall undefined, left out of the mean
    ok = sequence_metrics(gt[:4], gt[:4])
    assert ok["false_tracking"] == 0.0 and ok["lost_recall"] is None
    mm = mean_metrics([m, ok])
    assert mm["lost_recall"] == 0.5 and mm["false_tracking"] == 1 / 8


def test_tracked_share():
    assert tracked_share(np.array([1.0] * 10)) == 1.0
    ious = np.array([0.5] * 20 + [0.0] * 10 + [0.5] * 10)
    assert tracked_share(ious, lost_run=10) == 0.5
    assert tracked_share(np.array([0.5, 0.0, 0.5] * 10), lost_run=3) == 1.0


def test_mean_metrics():
    a = sequence_metrics(np.array([[0, 0, 10, 10]], float), np.array([[0, 0, 10, 10]], float))
    b = sequence_metrics(np.array([[50, 50, 10, 10]], float), np.array([[0, 0, 10, 10]], float))
    m = mean_metrics([a, b])
    assert np.isclose(m["mean_iou"], 0.5) and m["frames"] == 2 and m["sequences"] == 2


def test_layouts(tmp_path):
    import cv2

    img = np.zeros((20, 30, 3), np.uint8)
    otb = tmp_path / "otb" / "Seq1"
    (otb / "img").mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(otb / "img" / f"{i + 1:04d}.jpg"), img)
    (otb / "groundtruth_rect.txt").write_text("1,2,3,4\n2\t3\t4\t5\n3 4 5 6\n")
    uav = tmp_path / "uav"
    (uav / "data_seq" / "UAV123" / "car1").mkdir(parents=True)
    (uav / "anno" / "UAV123").mkdir(parents=True)
    for i in range(4):
        cv2.imwrite(str(uav / "data_seq" / "UAV123" / "car1" / f"{i + 1:06d}.jpg"), img)
    (uav / "anno" / "UAV123" / "car1.txt").write_text("1,1,5,5\nNaN,NaN,NaN,NaN\n2,2,5,5\n")  # 3 lines, 4 images
    s = find_sequences(tmp_path / "otb")
    assert [x.name for x in s] == ["Seq1"] and len(s[0]) == 3
    np.testing.assert_allclose(s[0].gt_xywh[0], [0, 1, 3, 4])  # 1-based -> 0-based
    assert s[0].image(0).shape == (20, 30, 3)
    u = find_sequences(uav)
    assert [x.name for x in u] == ["car1"] and len(u[0]) == 3
    assert np.isnan(u[0].gt_xywh[1]).all()
    assert len(find_sequences(otb)) == 1  # a single sequence folder
    np.testing.assert_allclose(load_groundtruth(otb / "groundtruth_rect.txt")[2], [2, 3, 5, 6])


def test_tre_starts_begin_on_annotated_frames():
    """OTB TRE: k start frames at i * N / k, each moved on to the first annotated frame, each
    running to the end; @0 is the whole sequence; k = 1 is the one-pass evaluation."""
    from pathlib import Path

    from companion.eval.datasets import Sequence

    gt = np.array([[1, 1, 5, 5]] * 12, float)
    gt[4:6] = np.nan  # out of view: a start at 4 moves on to 6
    gt[8, 2] = 0.0  # a zero-size box is no start either
    s = Sequence("s", [Path(f"{i}.jpg") for i in range(12)], gt)
    assert [x.name for x in s.starts(1)] == ["s@0"] and len(s.starts(1)[0]) == 12
    segs = s.starts(3)  # nominal starts 0, 4, 8
    assert [x.name for x in segs] == ["s@0", "s@6", "s@9"]
    assert [len(x) for x in segs] == [12, 6, 3]
    np.testing.assert_array_equal(segs[1].gt_xywh, gt[6:])
    assert segs[2].frames[0] == Path("9.jpg")
    assert [x.name for x in s.starts(12)][:5] == ["s@0", "s@1", "s@2", "s@3", "s@6"]  # duplicates dropped
    import pytest

    with pytest.raises(ValueError):
        s.starts(0)
