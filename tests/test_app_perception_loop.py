"""Perception never blocks the asyncio loop (issue 4): the app's 100 Hz setpoint stream keeps the
spine's rate and gap bounds while the real embedded detector and tracker run on every frame.

The whole product pipeline is real: build_app (image-folder camera at the profile's rate, the
embedded detector, the tracker, the visual controller), MAVSDK over UDP, and the mock PX4 in its
own process; the bounds are asserted on what the mock received.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion.config import load_profile
from companion.io.camera import open_camera
from companion.io.prompt import PointPrompt
from companion.pipeline import build_app
from px4mock import MockPx4Process, deployed_priority, free_udp_port

SOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sot" / "person11"
pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]


def _frames(folder: Path, n: int) -> tuple[float, float]:
    """n frames of person11 at 960x544 (the camera's size), and the first frame's target centre there."""
    imgs = sorted((SOT / "img").glob("*.jpg"))[:n]
    x, y, w, h = [float(v) for v in (SOT / "groundtruth_rect.txt").read_text().splitlines()[0].replace("\t", ",").split(",")[:4]]
    sx = sy = None
    for i, p in enumerate(imgs):
        im = cv2.imread(str(p))
        sx, sy = 960.0 / im.shape[1], 544.0 / im.shape[0]
        cv2.imwrite(str(folder / f"{i:04d}.jpg"), cv2.resize(im, (960, 544), interpolation=cv2.INTER_AREA))
    return (x - 1 + w / 2) * sx, (y - 1 + h / 2) * sy


@pytest.mark.skipif(not SOT.is_dir(), reason="../shared/data/sot not beside the checkout")
async def test_setpoint_stream_keeps_rate_while_the_detector_runs_on_every_frame(tmp_path):
    cam = tmp_path / "cam"
    cam.mkdir()
    # 241 frames at 20 Hz = 12 s of video (its end is a camera loss): start-up, the pre-OFFBOARD
    # stream and the 4 s window end well before it
    cx, cy = _frames(cam, 241)
    port = free_udp_port()
    prof = load_profile("indoor").with_overrides({
        "link.connect_url": f"udpin://127.0.0.1:{port}", "camera.rate_hz": 20.0,
        "safety.pre_offboard_stream_s": 1.2,
    })
    app = build_app(prof, camera=open_camera(str(cam), prof.camera), handle_signals=False)
    log = tmp_path / "mock.jsonl"
    with deployed_priority():
        task = asyncio.ensure_future(app.run())
        await asyncio.sleep(0.2)
        mock = MockPx4Process(port, log)
        try:
            t_end = time.monotonic() + 15.0
            while app.state.value != "WAITING_FOR_TARGET" and time.monotonic() < t_end:
                await asyncio.sleep(0.02)
            assert app.state.value == "WAITING_FOR_TARGET", app.last_reason
            app.inbox.put(PointPrompt(cx, cy))
            t_end = time.monotonic() + 10.0
            while app.state.value != "OFFBOARD_TRACKING" and time.monotonic() < t_end:
                await asyncio.sleep(0.02)
            assert app.state.value == "OFFBOARD_TRACKING", app.last_reason
            frames0 = app.counters.frames
            t0 = time.monotonic()
            await asyncio.sleep(4.0)
            t1 = time.monotonic()
            frames1 = app.counters.frames
            state = app.state.value
        finally:
            app.request_stop("test end")
            await asyncio.wait_for(task, 10.0)
            recs = mock.records()
            mock.stop()
    assert state in ("OFFBOARD_TRACKING", "COASTING"), app.last_reason
    processed = frames1 - frames0
    assert processed >= 10, f"perception processed only {processed} frames in {t1 - t0:.1f} s"
    win = np.array([r["t_s"] for r in recs if r["kind"] == "setpoint" and t0 <= r["t_s"] <= t1])
    gaps = np.diff(win)
    rate = 1.0 / np.median(gaps)
    print(f"{processed / (t1 - t0):.1f} frames/s through the detector; setpoints: median {rate:.1f} Hz, "
          f"max gap {gaps.max() * 1e3:.1f} ms, p99 {np.percentile(gaps, 99) * 1e3:.1f} ms")
    assert rate >= 95.0
    assert gaps.max() <= 0.050
