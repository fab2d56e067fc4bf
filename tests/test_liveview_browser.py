"""The live view in a real browser: headless Chromium (Debian's chromium + chromium-driver, driven by
Selenium; nothing downloaded) against the real app flying in the simulator (tests/operator_harness.py:
simulator peer process + App with the operator side attached).

It loads the page, sees the annotated MJPEG stream (white box on the detection), clicks the target,
the app starts tracking it (PX4 goes OFFBOARD, the red target box appears in the stream), takes a
screenshot (tmp dir + /work/notes/liveview.png), and "release" hands back: the mock PX4 is in HOLD.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from operator_harness import Flight, free_port, write_profile

CHROMIUM, DRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
NOTES = Path(__file__).resolve().parents[1].parent / "notes"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

# Pixel statistics of the <img> as the browser shows it (drawn to a canvas: same origin).
PIXELS_JS = """
const img = document.getElementById('stream');
const [x0, y0, x1, y1] = arguments[0];
const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
const g = c.getContext('2d'); g.drawImage(img, 0, 0);
const d = g.getImageData(x0, y0, Math.max(1, x1 - x0), Math.max(1, y1 - y0)).data;
let white = 0, red = 0, n = d.length / 4;
for (let i = 0; i < d.length; i += 4) {
  const r = d[i], gg = d[i + 1], b = d[i + 2];
  if (r > 215 && gg > 215 && b > 215) white++;
  if (r > 170 && gg < 90 && b < 90) red++;
}
return {white: white, red: red, n: n, w: img.naturalWidth, h: img.naturalHeight};
"""


def _driver(tmp: Path):
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = str(CHROMIUM)
    opts.page_load_strategy = "eager"  # the MJPEG <img> never finishes loading
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", "--window-size=1100,760", f"--user-data-dir={tmp / 'chromium-profile'}"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(str(DRIVER)), options=opts)


def _ring(box, pad: int) -> list[int]:
    """A band around a box's left edge, where its outline is drawn (frame pixels)."""
    x, y, w, h = box
    return [max(0, int(x) - pad), int(y + 0.25 * h), int(x) + pad + 1, int(y + 0.75 * h)]


def _overlap(st: dict) -> float:
    t, dets = st.get("target_box_xywh_px"), st.get("detections_xywh_px") or []
    if t is None or not dets:
        return 0.0
    best = 0.0
    for d in dets:
        ix = max(0.0, min(t[0] + t[2], d[0] + d[2]) - max(t[0], d[0]))
        iy = max(0.0, min(t[1] + t[3], d[1] + d[3]) - max(t[1], d[1]))
        inter = ix * iy
        best = max(best, inter / (t[2] * t[3] + d[2] * d[3] - inter))
    return best


@pytest.mark.skipif(not (CHROMIUM.exists() and DRIVER.exists()),
                    reason="needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)")
def test_click_to_track_and_release_in_the_browser(tmp_path):
    pytest.importorskip("selenium")
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    prof = write_profile(tmp_path / "profile.toml", free_port())
    with Flight(tmp_path, prof) as f:
        st = f.wait(lambda: (s := f.status()) and s["flight_state"] == "WAITING_FOR_TARGET"
                    and s["detections_xywh_px"] and s, 90, "the app waiting with detections")
        assert f.mock_state()["mode"] == "POSCTL"
        drv = _driver(tmp_path)
        try:
            drv.get(f.url + "/")
            WebDriverWait(drv, 30).until(lambda d: d.execute_script(
                "const i = document.getElementById('stream'); return i.complete && i.naturalWidth > 0"))
            img = drv.find_element(By.ID, "stream")
            box = st["detections_xywh_px"][0]
            # The annotated stream: the detection's outline is white in the picture the browser shows.
            px = WebDriverWait(drv, 20).until(lambda d: (p := d.execute_script(PIXELS_JS, _ring(box, 3))) and p["white"] > 10 and p)
            assert (px["w"], px["h"]) == (960, 544)
            assert drv.find_element(By.ID, "flight").text == "WAITING_FOR_TARGET"
            assert drv.find_element(By.ID, "link").text == "yes"

            # Click the target's centre (CSS pixels of the scaled <img>; the page scales it to frame pixels).
            rect = drv.execute_script("return document.getElementById('stream').getBoundingClientRect().toJSON()")
            s = rect["width"] / 960.0
            cx, cy = (box[0] + box[2] / 2) * s, (box[1] + box[3] / 2) * s
            ActionChains(drv).move_to_element_with_offset(img, int(cx - rect["width"] / 2),
                                                          int(cy - rect["height"] / 2)).click().perform()
            WebDriverWait(drv, 10).until(lambda d: "sent" in d.find_element(By.ID, "msg").text)
            st = f.wait(lambda: (s2 := f.status()) and s2["flight_state"] in ("OFFBOARD_TRACKING", "COASTING") and s2,
                        30, "OFFBOARD tracking after the click")
            assert f.mock_state()["mode"] == "OFFBOARD"
            tb = st["target_box_xywh_px"]
            assert tb is not None and abs(tb[0] + tb[2] / 2 - (box[0] + box[2] / 2)) < 60
            # The target is drawn in red in the stream, and the page shows the state.
            WebDriverWait(drv, 20).until(lambda d: (
                (t := f.status()["target_box_xywh_px"]) is not None and d.execute_script(PIXELS_JS, _ring(t, 4))["red"] > 10))
            WebDriverWait(drv, 10).until(lambda d: d.find_element(By.ID, "track").text in ("tracking", "coasting"))
            WebDriverWait(drv, 10).until(lambda d: d.find_element(By.ID, "offboard").text == "yes")
            # For the picture: give the EKF a few seconds to settle on the detection after the jolt of
            # the OFFBOARD start (no assertion: the tracker's lag is the tracker's business).
            try:
                f.wait(lambda: _overlap(f.status()) > 0.5, 8, "target box on the detection")
            except AssertionError:
                pass
            time.sleep(0.5)
            shot = tmp_path / "liveview.png"
            drv.save_screenshot(str(shot))
            assert shot.stat().st_size > 10000
            if NOTES.is_dir():
                shutil.copyfile(shot, NOTES / "liveview.png")

            # Release: the app hands back, PX4 holds.
            drv.find_element(By.ID, "release").click()
            f.wait(lambda: f.mock_state()["mode"] == "HOLD", 15, "PX4 HOLD after release")
            st = f.wait(lambda: (s3 := f.status()) and s3["flight_state"] == "WAITING_FOR_TARGET" and s3, 10, "waiting again")
            assert st["track_state"] == "idle" and not st["offboard_active"]
            WebDriverWait(drv, 10).until(lambda d: d.find_element(By.ID, "track").text == "idle")
            assert "released" in drv.find_element(By.ID, "msg").text
            drv.save_screenshot(str(tmp_path / "liveview_released.png"))
        finally:
            drv.quit()
        assert f.stop_app() == 0
