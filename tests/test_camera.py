"""companion.io.camera: image folders (sorted, paced, corrupt files skipped, end = loss), video files."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from companion.config import CameraConfig
from companion.io.camera import CameraError, open_camera
from companion.protocols import CameraSource

W, H = 64, 48


def cfg(**kw):
    base = dict(width_px=W, height_px=H, cx_px=W / 2, cy_px=H / 2, rate_hz=200.0, stale_s=0.5)
    base.update(kw)
    return CameraConfig(**base)


def img(i: int) -> np.ndarray:
    a = np.zeros((H, W, 3), np.uint8)
    a[:, :, 1] = 20 * i  # the index, readable after JPEG
    return a


def drain(cam, timeout_s=20.0):
    frames = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        f = cam.latest()
        if f is not None:
            frames.append(f)
        elif cam.ended:
            f = cam.latest()
            if f is not None:
                frames.append(f)
            break
        else:
            time.sleep(0.001)
    return frames


def test_image_folder_sorted_corrupt_skipped_end_is_loss(tmp_path):
    names = ["b_002.png", "a_001.png", "c_003.jpg", "d_004.png", "f_006.png"]
    idx = {"a_001.png": 1, "b_002.png": 2, "c_003.jpg": 3, "d_004.png": 4, "f_006.png": 6}
    for n in names:
        cv2.imwrite(str(tmp_path / n), img(idx[n]))
    (tmp_path / "e_005.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not a jpeg")  # corrupt
    (tmp_path / "notes.txt").write_text("ignored")
    cam = open_camera(str(tmp_path), cfg())
    assert isinstance(cam, CameraSource)
    cam.start()
    frames = drain(cam)
    cam.close()
    assert cam.ended
    assert cam.corrupt == 1
    assert len(frames) + cam.dropped == 5
    seen = [int(round(f.image_bgr[0, 0, 1] / 20)) for f in frames]
    assert seen == sorted(seen) and set(seen) <= {1, 2, 3, 4, 6}
    assert all(f.image_bgr.shape == (H, W, 3) for f in frames)
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)


def test_image_folder_paced_newest_only_and_resized(tmp_path):
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), np.full((H * 2, W * 2, 3), 10 * i, np.uint8))
    cam = open_camera(str(tmp_path), cfg(rate_hz=50.0))
    cam.start()
    while not cam.ended:  # a consumer that never keeps up: only the newest survives
        time.sleep(0.01)
    f = cam.latest()
    cam.close()
    assert f is not None and f.image_bgr.shape == (H, W, 3)  # resized to the profile's size
    assert int(f.image_bgr[0, 0, 0]) == 50  # the last image, the newest
    assert cam.dropped == 5 and cam.latest() is None


def test_video_file_written_by_cv2(tmp_path):
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W, H))
    assert vw.isOpened()
    for i in range(10):
        vw.write(img(i))
    vw.release()
    cam = open_camera(str(path), cfg())
    cam.start()
    frames = drain(cam)
    cam.close()
    assert cam.ended and len(frames) + cam.dropped == 10 and cam.corrupt == 0
    seen = [int(round(f.image_bgr[..., 1].mean() / 20)) for f in frames]
    assert seen == sorted(seen)


def test_bad_sources_are_clear_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"nope")
    for src, words in ((str(tmp_path / "missing.mp4"), "not a device"), (str(tmp_path / "empty"), "no images"),
                       ("/dev/video99", "no such device"), (str(bad), "not a video")):
        with pytest.raises(CameraError, match=None) as e:
            open_camera(src, cfg())
        assert words in str(e.value), (src, str(e.value))
